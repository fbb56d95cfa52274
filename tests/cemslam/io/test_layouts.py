"""ScanNet exports and Replica (NICE-SLAM) sequences read as the TUM folder of the same pixels."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.config import load_config
from cemslam.errors import DatasetError
from cemslam.geometry.trajectory import Trajectory, read_tum, write_tum
from cemslam.io.layouts import LAYOUTS, detect_format, open_sequence
from cemslam.io.replica import DEPTH_UNITS_PER_M
from cemslam.io.tum import DatasetConfig, TumSequence
from cemslam.slam.pipeline import run_sequence

N = 10


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]


def _tum_twin(sample_dir: Path, out: Path, depth_fn: object) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A TUM folder of the first frames of the sample, timestamps k / 30 s, depth ``depth_fn(tum_units)``;
    returns the depth PNG arrays and the poses."""
    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True)
    rgb, depth = _lines(sample_dir / "rgb.txt")[:N], _lines(sample_dir / "depth.txt")[:N]
    poses = read_tum(sample_dir / "groundtruth.txt").interpolate(np.array([float(ln.split()[0]) for ln in rgb]))
    depths, r_lines, d_lines = [], [], []
    for k in range(N):
        t = k / 30.0
        shutil.copy(sample_dir / rgb[k].split()[1], out / "rgb" / f"{k}.png")
        d = depth_fn(cv2.imread(str(sample_dir / depth[k].split()[1]), cv2.IMREAD_UNCHANGED))
        cv2.imwrite(str(out / "depth" / f"{k}.png"), d)
        depths.append(d)
        r_lines.append(f"{t!r} rgb/{k}.png")
        d_lines.append(f"{t!r} depth/{k}.png")
    (out / "rgb.txt").write_text("\n".join(r_lines) + "\n")
    (out / "depth.txt").write_text("\n".join(d_lines) + "\n")
    write_tum(out / "groundtruth.txt", Trajectory(np.arange(N) / 30.0, poses))
    shutil.copy(sample_dir / "calibration.txt", out / "calibration.txt")
    return depths, list(poses)


def _mm(d: np.ndarray) -> np.ndarray:
    return np.round(d.astype(np.float64) / 5.0).astype(np.uint16)


def _replica_units(d: np.ndarray) -> np.ndarray:
    return np.round(d.astype(np.float64) / 5000.0 * DEPTH_UNITS_PER_M).astype(np.uint16)


@pytest.fixture(scope="module")
def scannet(tmp_path_factory: pytest.TempPathFactory, sample_dir: Path) -> tuple[Path, Path]:
    """A ScanNet export (colour at twice the depth's size, mm depth, poses, depth intrinsics) and its TUM twin."""
    root = tmp_path_factory.mktemp("scannet")
    twin = root / "tum"
    depths, poses = _tum_twin(sample_dir, twin, _mm)
    scene = root / "scene0000_00"
    for sub in ("color", "depth", "pose", "intrinsic"):
        (scene / sub).mkdir(parents=True)
    for k in range(N):
        rgb = cv2.imread(str(twin / "rgb" / f"{k}.png"))
        cv2.imwrite(str(scene / "color" / f"{k}.png"), cv2.resize(rgb, None, fx=2, fy=2,
                                                                  interpolation=cv2.INTER_NEAREST))
        cv2.imwrite(str(scene / "depth" / f"{k}.png"), depths[k])
        np.savetxt(scene / "pose" / f"{k}.txt", poses[k])
    fx, fy, cx, cy = (float(v) for v in (twin / "calibration.txt").read_text().split()[:4])
    np.savetxt(scene / "intrinsic" / "intrinsic_depth.txt",
               np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    (scene / "pose" / "3.txt").write_text("-inf -inf -inf -inf\n" * 4)  # (ScanNet's mark of a lost pose)
    return scene, twin


@pytest.fixture(scope="module")
def replica(tmp_path_factory: pytest.TempPathFactory, sample_dir: Path) -> tuple[Path, Path]:
    """A Replica (NICE-SLAM) sequence (depth at 6553.5 units per metre, traj.txt) and its TUM twin."""
    root = tmp_path_factory.mktemp("replica")
    twin = root / "tum"
    depths, poses = _tum_twin(sample_dir, twin, _replica_units)
    seq = root / "office0"
    (seq / "results").mkdir(parents=True)
    for k in range(N):
        shutil.copy(twin / "rgb" / f"{k}.png", seq / "results" / f"frame{k:06d}.png")
        cv2.imwrite(str(seq / "results" / f"depth{k:06d}.png"), depths[k])
    np.savetxt(seq / "traj.txt", np.array([T.reshape(-1) for T in poses]))
    shutil.copy(twin / "calibration.txt", seq / "calibration.txt")  # (the sample's camera, not Replica's)
    return seq, twin


@pytest.mark.parametrize(("layout", "scale"), [("scannet", 1000.0), ("replica", DEPTH_UNITS_PER_M)])
def test_frames_and_trajectory_as_the_tum_twin(layout: str, scale: float, scannet: tuple[Path, Path],
                                               replica: tuple[Path, Path], tmp_path: Path) -> None:
    seq_dir, twin = scannet if layout == "scannet" else replica
    assert detect_format(seq_dir) == layout and layout in LAYOUTS
    a, b = open_sequence(seq_dir), TumSequence(twin, DatasetConfig(depth_scale=scale))
    assert len(a) == len(b) == N
    assert a.calibration()[0] == b.calibration()[0]
    for i in (0, 5):
        fa, fb = a.frame(i), b.frame(i)
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth_m, fb.depth_m)
    gt = a.groundtruth()
    assert len(gt) == (N - 1 if layout == "scannet" else N)  # (ScanNet: the -inf pose left out)
    base = ["output.plot=false", "runtime.model_process=false"]
    ra = run_sequence(seq_dir, tmp_path / "a", load_config(None, base))
    rb = run_sequence(twin, tmp_path / "b", load_config(None, [*base, f"dataset.depth_scale={scale}"]))
    np.testing.assert_array_equal(ra.optimized.T_world_cam, rb.optimized.T_world_cam)


def test_bad_replica_trajectory_and_no_layout(replica: tuple[Path, Path], tmp_path: Path) -> None:
    seq_dir, _ = replica
    bad = tmp_path / "bad"
    shutil.copytree(seq_dir, bad)
    (bad / "traj.txt").write_text("1 0 0 0\n")
    with pytest.raises(Exception, match="traj.txt"):
        open_sequence(bad).groundtruth()
    with pytest.raises(DatasetError, match="ScanNet export"):
        detect_format(tmp_path)
