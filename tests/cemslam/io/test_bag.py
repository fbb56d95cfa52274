"""ROS bags (ROS 1 and ROS 2, raw and compressed, both depth encodings) read as the TUM folder of the same
frames; the errors for a bag without images, without intrinsics, with an unknown depth encoding, truncated."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from cemslam.cli import main  # noqa: E402
from cemslam.config import load_config  # noqa: E402
from cemslam.errors import CalibrationError, DatasetError  # noqa: E402
from cemslam.io.layouts import detect_format, open_sequence  # noqa: E402
from cemslam.io.tum import DatasetConfig, TumSequence  # noqa: E402
from cemslam.slam.pipeline import run_sequence  # noqa: E402

N = 10


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]


@pytest.fixture(scope="module")
def tum_mm(tmp_path_factory: pytest.TempPathFactory, sample_dir: Path) -> Path:
    """The first frames of the bundled sample as a TUM folder with millimetre depth (``depth_scale`` 1000)."""
    out = tmp_path_factory.mktemp("bags") / "tum"
    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True)
    rgb, depth = _lines(sample_dir / "rgb.txt")[:N], _lines(sample_dir / "depth.txt")[:N]
    for ln in rgb:
        shutil.copy(sample_dir / ln.split()[1], out / ln.split()[1])
    for ln in depth:
        d = cv2.imread(str(sample_dir / ln.split()[1]), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(out / ln.split()[1]), np.round(d.astype(np.float64) / 5.0).astype(np.uint16))
    (out / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (out / "depth.txt").write_text("\n".join(depth) + "\n")
    shutil.copy(sample_dir / "calibration.txt", out / "calibration.txt")
    return out


def write_bag(tum: Path, out: Path, ros: int = 1, colour: str = "raw", depth: str = "16UC1",
              camera_info: bool = True, images: bool = True, mcap: bool = False) -> Path:
    """The frames of the TUM folder ``tum`` (millimetre depth) as a bag: ROS ``ros`` (1: ``out``.bag, 2: a folder),
    colour ``raw`` (rgb8) or ``png`` (CompressedImage), depth ``16UC1``, ``32FC1``, ``compressed`` (compressedDepth
    16UC1) or another encoding, with or without the colour camera_info; ROS 2 in sqlite3, or MCAP with ``mcap``."""
    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    T = store.types
    fx, fy, cx, cy = (float(v) for v in (tum / "calibration.txt").read_text().split()[:4])

    def header(t: float) -> object:
        sec = int(t)
        stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))
        if ros == 1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="camera")
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="camera")

    plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    writer = Writer1(out.with_suffix(".bag")) if ros == 1 else Writer2(out, version=8, storage_plugin=plugin)
    ser = store.serialize_ros1 if ros == 1 else store.serialize_cdr
    with writer:
        def conn(topic: str, typ: str) -> object:
            return writer.add_connection(topic, typ, typestore=store)

        if images:
            c_rgb = conn("/camera/rgb/image_color" + ("/compressed" if colour == "png" else ""),
                         "sensor_msgs/msg/CompressedImage" if colour == "png" else "sensor_msgs/msg/Image")
            c_depth = conn("/camera/depth/image" + ("/compressedDepth" if depth == "compressed" else ""),
                           "sensor_msgs/msg/CompressedImage" if depth == "compressed" else "sensor_msgs/msg/Image")
        c_info = conn("/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo") if camera_info else None
        Image, Compressed = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CompressedImage"]
        for ln_rgb, ln_depth in zip(_lines(tum / "rgb.txt"), _lines(tum / "depth.txt"), strict=True):
            t_rgb, f_rgb = float(ln_rgb.split()[0]), tum / ln_rgb.split()[1]
            t_d, f_d = float(ln_depth.split()[0]), tum / ln_depth.split()[1]
            rgb = cv2.cvtColor(cv2.imread(str(f_rgb)), cv2.COLOR_BGR2RGB)
            h, w = rgb.shape[:2]
            if images:
                if colour == "png":
                    msg = Compressed(header=header(t_rgb), format="png", data=np.fromfile(f_rgb, np.uint8))
                else:
                    msg = Image(header=header(t_rgb), height=h, width=w, encoding="rgb8", is_bigendian=0,
                                step=3 * w, data=rgb.reshape(-1))
                writer.write(c_rgb, int(t_rgb * 1e9), ser(msg, msg.__msgtype__))
                mm = cv2.imread(str(f_d), cv2.IMREAD_UNCHANGED)
                if depth == "compressed":
                    ok, png = cv2.imencode(".png", mm)
                    data = np.concatenate([np.frombuffer(struct.pack("<iff", 0, 0.0, 0.0), np.uint8), png.reshape(-1)])
                    msg = Compressed(header=header(t_d), format="16UC1; compressedDepth png", data=data)
                elif depth == "32FC1":
                    m = (mm.astype(np.float32) / np.float32(1000.0))
                    m[mm == 0] = np.nan
                    msg = Image(header=header(t_d), height=h, width=w, encoding="32FC1", is_bigendian=0, step=4 * w,
                                data=m.view(np.uint8).reshape(-1))
                else:
                    msg = Image(header=header(t_d), height=h, width=w, encoding=depth, is_bigendian=0, step=2 * w,
                                data=mm.astype("<u2").view(np.uint8).reshape(-1))
                writer.write(c_depth, int(t_d * 1e9), ser(msg, msg.__msgtype__))
            if c_info is not None:
                K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], float)
                R = np.eye(3).reshape(-1)
                P = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], float)
                roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                           do_rectify=False)
                kw = (dict(D=np.zeros(5), K=K, R=R, P=P) if ros == 1 else dict(d=np.zeros(5), k=K, r=R, p=P))
                msg = T["sensor_msgs/msg/CameraInfo"](header=header(t_rgb), height=h, width=w,
                                                      distortion_model="plumb_bob", binning_x=0, binning_y=0,
                                                      roi=roi, **kw)
                writer.write(c_info, int(t_rgb * 1e9), ser(msg, msg.__msgtype__))
    return out.with_suffix(".bag") if ros == 1 else out


@pytest.mark.parametrize(("ros", "colour", "depth", "mcap"), [
    (1, "raw", "16UC1", False), (2, "png", "compressed", False), (2, "raw", "32FC1", False), (1, "png", "32FC1", False),
    (2, "raw", "16UC1", True)])
def test_a_bag_reads_as_the_tum_folder_of_its_frames(tum_mm: Path, tmp_path: Path, ros: int, colour: str,
                                                     depth: str, mcap: bool) -> None:
    bag = write_bag(tum_mm, tmp_path / "rec", ros, colour, depth, mcap=mcap)
    assert detect_format(bag) == "bag"
    a, b = open_sequence(bag), TumSequence(tum_mm, DatasetConfig(depth_scale=1000.0))
    assert (a.colour_topic.startswith("/camera/rgb"), a.depth_topic.startswith("/camera/depth")) == (True, True)
    assert len(a) == len(b) == N
    np.testing.assert_allclose(a.timestamps_s, b.timestamps_s, atol=1e-6)
    assert a.calibration() == b.calibration()
    for i in (0, 6):
        fa, fb = a.frame(i), b.frame(i)
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth_m, fb.depth_m)


def test_the_run_on_a_bag_gives_the_folder_s_trajectory(tum_mm: Path, tmp_path: Path) -> None:
    bag = write_bag(tum_mm, tmp_path / "rec", 2, "raw", "16UC1")
    base = ["output.plot=false", "runtime.model_process=false"]
    ra = run_sequence(bag, tmp_path / "a", load_config(None, base))
    rb = run_sequence(tum_mm, tmp_path / "b", load_config(None, [*base, "dataset.depth_scale=1000"]))
    np.testing.assert_array_equal(ra.raw.T_world_cam, rb.raw.T_world_cam)
    np.testing.assert_array_equal(ra.optimized.T_world_cam, rb.optimized.T_world_cam)


def test_cli_topics_and_convert(tum_mm: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_bag(tum_mm, tmp_path / "rec", 1, "raw", "16UC1")
    assert main(["run", str(bag), "--out", str(tmp_path / "o"), "--set", "output.plot=false", "--max-frames", "3",
                 "--topics", "/camera/rgb/image_color", "/camera/depth/image"]) == 0
    assert f"{bag}: ROS bag (detected)" in capsys.readouterr().out
    assert main(["convert", str(bag), str(tmp_path / "tum"), "-q"]) == 0
    np.testing.assert_array_equal(TumSequence(tmp_path / "tum").frame(4).depth_m,
                                  TumSequence(tum_mm, DatasetConfig(depth_scale=1000.0)).frame(4).depth_m)


def test_bag_errors(tum_mm: Path, tmp_path: Path) -> None:
    no_images = write_bag(tum_mm, tmp_path / "a", 1, images=False)
    with pytest.raises(DatasetError, match="no colour image topic"):
        open_sequence(no_images)
    no_info = write_bag(tum_mm, tmp_path / "b", 2, camera_info=False)
    with pytest.raises(CalibrationError, match="--intrinsics"):
        open_sequence(no_info).calibration()
    assert open_sequence(no_info, DatasetConfig(intrinsics=[292.5, 292.5, 160.0, 120.0])).calibration()[0][0] == 292.5
    odd = write_bag(tum_mm, tmp_path / "c", 1, depth="8UC1")
    with pytest.raises(DatasetError, match="depth encoding '8UC1'"):
        open_sequence(odd)
    with pytest.raises(DatasetError, match="no image topic /nope"):
        open_sequence(odd, DatasetConfig(topics=["/nope", "/camera/depth/image"]))
    good = write_bag(tum_mm, tmp_path / "d", 1)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DatasetError, match="cut.bag"):
        open_sequence(cut)
