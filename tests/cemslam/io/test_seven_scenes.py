"""7-Scenes sequences read as they are downloaded: the same trajectory as the TUM folder of the same pixels."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.cli import main
from cemslam.config import load_config
from cemslam.errors import CemslamError, DatasetError
from cemslam.geometry.trajectory import read_tum, write_tum
from cemslam.io.convert import convert_to_tum
from cemslam.io.layouts import detect_format, open_sequence
from cemslam.io.seven_scenes import FRAME_RATE_HZ, NO_DEPTH_MM, SevenScenesSequence
from cemslam.io.tum import DatasetConfig, TumSequence
from cemslam.slam.pipeline import run_sequence

N = 12


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory, sample_dir: Path) -> tuple[Path, Path]:
    """The first frames of the bundled sample twice: as a 7-Scenes sequence (depth in mm, a hole as 65535, poses
    per frame, no timestamps; the sample's calibration.txt, since its images are 320x240) and as a TUM folder of
    the same pixels (depth in mm, ``depth_scale`` 1000, the holes 0, timestamps k / 30 s)."""
    root = tmp_path_factory.mktemp("layouts")
    seven, tum = root / "seq-01", root / "tum"
    seven.mkdir()
    for sub in ("rgb", "depth"):
        (tum / sub).mkdir(parents=True)
    rgb, depth = _lines(sample_dir / "rgb.txt")[:N], _lines(sample_dir / "depth.txt")[:N]
    gt = read_tum(sample_dir / "groundtruth.txt")
    stamps = np.array([float(ln.split()[0]) for ln in rgb])
    poses = gt.interpolate(stamps)
    rgb_list, depth_list = [], []
    for k in range(N):
        t = k / FRAME_RATE_HZ
        shutil.copy(sample_dir / rgb[k].split()[1], seven / f"frame-{k:06d}.color.png")
        shutil.copy(sample_dir / rgb[k].split()[1], tum / "rgb" / f"{k}.png")
        d = cv2.imread(str(sample_dir / depth[k].split()[1]), cv2.IMREAD_UNCHANGED)
        mm = np.round(d.astype(np.float64) / 5.0).astype(np.uint16)  # (TUM units 1/5000 m -> mm)
        mm[:4, :4] = 0  # a hole
        cv2.imwrite(str(tum / "depth" / f"{k}.png"), mm)
        cv2.imwrite(str(seven / f"frame-{k:06d}.depth.png"), np.where(mm == 0, NO_DEPTH_MM, mm).astype(np.uint16))
        np.savetxt(seven / f"frame-{k:06d}.pose.txt", poses[k])
        rgb_list.append(f"{t!r} rgb/{k}.png")
        depth_list.append(f"{t!r} depth/{k}.png")
    (tum / "rgb.txt").write_text("\n".join(rgb_list) + "\n")
    (tum / "depth.txt").write_text("\n".join(depth_list) + "\n")
    from cemslam.geometry.trajectory import Trajectory

    write_tum(tum / "groundtruth.txt", Trajectory(np.arange(N) / FRAME_RATE_HZ, poses))
    shutil.copy(sample_dir / "calibration.txt", tum / "calibration.txt")
    shutil.copy(sample_dir / "calibration.txt", seven / "calibration.txt")
    return seven, tum


def test_detect_the_layout(pair: tuple[Path, Path], tmp_path: Path) -> None:
    seven, tum = pair
    assert detect_format(seven) == "7scenes" and detect_format(tum) == "tum"
    assert isinstance(open_sequence(seven), SevenScenesSequence)
    with pytest.raises(DatasetError, match="rgb.txt"):  # (--format tum on a 7-Scenes folder)
        open_sequence(seven, DatasetConfig(format="tum"))
    with pytest.raises(DatasetError, match="7-Scenes sequence frame-XXXXXX.color.png"):
        detect_format(tmp_path)
    with pytest.raises(DatasetError, match="not found"):
        detect_format(tmp_path / "nope")


def test_frames_depth_and_ground_truth_as_the_tum_folder(pair: tuple[Path, Path]) -> None:
    seven, tum = pair
    a, b = open_sequence(seven), TumSequence(tum, DatasetConfig(depth_scale=1000.0))
    assert len(a) == len(b) == N
    np.testing.assert_array_equal(a.timestamps_s, b.timestamps_s)
    fa, fb = a.frame(3), b.frame(3)
    np.testing.assert_array_equal(fa.rgb, fb.rgb)
    np.testing.assert_array_equal(fa.depth_m, fb.depth_m)
    assert fa.depth_m[0, 0] == 0.0  # (65535: no reading)
    ga, gb = a.groundtruth(), b.groundtruth()
    np.testing.assert_allclose(ga.T_world_cam, gb.T_world_cam, atol=1e-8)
    np.testing.assert_array_equal(ga.timestamps_s, np.arange(N) / FRAME_RATE_HZ)


def test_the_run_gives_the_trajectory_of_the_tum_folder(pair: tuple[Path, Path], tmp_path: Path) -> None:
    seven, tum = pair
    base = ["output.plot=false", "runtime.model_process=false"]
    ra = run_sequence(seven, tmp_path / "a", load_config(None, base))
    rb = run_sequence(tum, tmp_path / "b", load_config(None, [*base, "dataset.depth_scale=1000"]))
    np.testing.assert_array_equal(ra.raw.T_world_cam, rb.raw.T_world_cam)
    np.testing.assert_array_equal(ra.optimized.T_world_cam, rb.optimized.T_world_cam)
    assert ra.report["metrics"]["raw"]["ate"]["rmse"] == rb.report["metrics"]["raw"]["ate"]["rmse"]


def test_without_calibration_txt_the_7scenes_camera(pair: tuple[Path, Path], tmp_path: Path) -> None:
    seven, _ = pair
    bare = tmp_path / "seq-03"
    shutil.copytree(seven, bare)
    (bare / "calibration.txt").unlink()
    seq = open_sequence(bare)
    assert seq.calibration() == ((585.0, 585.0, 320.0, 240.0), ()) and seq.calibration_source == "camera '7scenes'"


def test_cli_says_what_it_reads(pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    seven, _ = pair
    assert main(["run", str(seven), "--out", str(tmp_path / "o"), "--set", "output.plot=false",
                 "--max-frames", "3"]) == 0
    assert f"{seven}: 7-Scenes sequence (detected)" in capsys.readouterr().out


def test_a_bad_pose_file_is_one_clear_error(pair: tuple[Path, Path], tmp_path: Path) -> None:
    seven, _ = pair
    bad = tmp_path / "seq-02"
    shutil.copytree(seven, bad)
    (bad / "frame-000002.pose.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(CemslamError, match="frame-000002.pose.txt: expected a 4x4"):
        open_sequence(bad).groundtruth()
    (bad / "frame-000002.pose.txt").unlink()
    assert open_sequence(bad).groundtruth() is None  # (a frame without a pose: no ground truth)


def test_convert_writes_the_same_frames_as_a_tum_folder(pair: tuple[Path, Path], tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    seven, tum = pair
    out = tmp_path / "converted"
    assert main(["convert", str(seven), str(out), "-q"]) == 0
    assert "12 frames of a 7-Scenes sequence written as a TUM folder" in capsys.readouterr().out
    a, b = open_sequence(seven), TumSequence(out)
    assert len(a) == len(b) == N
    for i in (0, 7):
        fa, fb = a.frame(i), b.frame(i)
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth_m, fb.depth_m)  # (mm -> 1/5000 m is exact)
    assert a.calibration() == b.calibration()
    np.testing.assert_allclose(a.groundtruth().T_world_cam, b.groundtruth().T_world_cam, atol=1e-8)
    # The runs give the same trajectory.
    base = load_config(None, ["output.plot=false", "runtime.model_process=false"])
    ra, rb = run_sequence(seven, tmp_path / "a", base), run_sequence(out, tmp_path / "b", base)
    np.testing.assert_array_equal(ra.optimized.T_world_cam, rb.optimized.T_world_cam)
    # A TUM folder converts to itself, and the output must be new.
    again = tmp_path / "again"
    assert convert_to_tum(tum, again, DatasetConfig(depth_scale=1000.0, format="tum")).frames == N
    np.testing.assert_array_equal(TumSequence(again).frame(5).depth_m,
                                  TumSequence(tum, DatasetConfig(depth_scale=1000.0)).frame(5).depth_m)
    with pytest.raises(DatasetError, match="not empty"):
        convert_to_tum(tum, again)


def test_near_depth_is_not_taken_for_a_wrong_unit(pair: tuple[Path, Path], tmp_path: Path) -> None:
    """7-Scenes depth is millimetres whatever ``dataset.depth_scale`` says: a close-up sequence (median depth under
    a metre) is no depth-unit error, as it would be if its millimetres were read at TUM's 5000 units per metre."""
    from cemslam.io.input_checks import check_depth_unit

    near = shutil.copytree(pair[0], tmp_path / "near")
    for f in near.glob("frame-*.depth.png"):
        mm = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(f), np.where(mm == NO_DEPTH_MM, mm, mm // 4).astype(np.uint16))
    seq = SevenScenesSequence(near, DatasetConfig())
    depth = seq.frame(0).depth_m
    assert float(np.median(depth[depth > 0])) < 1.0  # (at 5000 units per metre: under 0.2 m, implausible)
    assert check_depth_unit(seq).ok
