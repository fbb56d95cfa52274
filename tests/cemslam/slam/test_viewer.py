"""The Rerun observer on a synthetic stream: what it logs at which frame, dropping images it cannot keep up with,
and the one-line error without the Rerun SDK."""

from __future__ import annotations

import socket
import sys
import threading
import types
from pathlib import Path

import numpy as np
import pytest

from cemslam.backend.loop_closure import LoopClosure
from cemslam.config import ViewerConfig
from cemslam.errors import CemslamError
from cemslam.frontend.odometry import PreparedFrame
from cemslam.geometry.trajectory import Trajectory
from cemslam.slam.viewer import ENTITIES, ViewerError, import_rerun, open_viewer, recording_summary

H, W = 24, 32


def _frame(i: int, dynamic: bool) -> PreparedFrame:
    rng = np.random.default_rng(i)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    mask = np.zeros((H, W), bool)
    mask[: i + 1, :4] = True
    return PreparedFrame(gray=rgb[..., 1].copy(), depth_m=np.full((H, W), 1.5, np.float32),
                         intrinsics=np.array([30.0, 30.0, 16.0, 12.0]), index=i, timestamp_s=10.0 + i / 30, rgb=rgb,
                         dynamic_mask=mask if dynamic else None)


def _T(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _loop(i: int, j: int) -> LoopClosure:
    return LoopClosure(i=i, j=j, T_i_j=np.eye(4), cov_v_omega=np.eye(6), n_inliers=50, inlier_ratio=0.9,
                       rms_reproj_px=0.5, appearance_score=0.5)


def _stream(viewer, n: int, dynamic: bool = False, gt: Trajectory | None = None) -> None:  # noqa: ANN001
    """``n`` frames moving along x (flow from the second on), keyframes every 3, a loop at the last keyframe."""
    viewer.on_start(None, gt, range(n))
    for i in range(n):
        flow = None if i == 0 else np.full((H, W, 2), 2.0, np.float32)
        if flow is not None and dynamic:
            flow = (flow, np.zeros((H, W), bool))
        if i % 3 == 0:
            viewer.on_keyframe(i, _T(0.1 * i))
        if i == 6:
            viewer.on_loop(_loop(0, 6), _T(0.0), _T(0.6))
        viewer.on_frame(_frame(i, dynamic), flow, _T(0.1 * i))
    traj = Trajectory(np.arange(n) / 30.0, np.stack([_T(0.1 * i) for i in range(n)]))
    viewer.on_finish(traj, traj, None)
    viewer.close()


def test_a_stream_is_logged_at_its_frames(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    path = tmp_path / "run.rrd"
    gt = Trajectory(10.0 + np.arange(-5, 20) / 30, np.stack([_T(1.0 + 0.1 * i) for i in range(-5, 20)]))
    _stream(open_viewer(ViewerConfig(every=2), rrd=path), 8, dynamic=True, gt=gt)
    rec = recording_summary(path)
    camera = rec[ENTITIES["camera"]]
    assert camera["frames"] == list(range(8)) and camera["static"]  # a pose every frame, the pinhole once
    assert "Pinhole:image_from_camera" in camera["components"] and "Transform3D:translation" in camera["components"]
    for what in ("image", "depth", "dynamic_mask"):
        assert rec[ENTITIES[what]]["frames"] == [0, 2, 4, 6], what
    assert rec[ENTITIES["flow"]]["frames"] == [2, 4, 6]  # (no flow into frame 0)
    assert rec[ENTITIES["keyframes"]]["frames"] == [0, 3, 6]
    assert rec[ENTITIES["loops"]]["frames"] == [6]
    assert rec[ENTITIES["online"] + "/0"]["frames"] == [2, 4, 6, 7]  # (with the images, and the rest at the end)
    assert rec[ENTITIES["raw"]]["frames"] == rec[ENTITIES["optimized"]]["frames"] == [7]  # at the end
    assert rec[ENTITIES["ground_truth"]]["static"]
    assert ENTITIES["map"] not in rec and ENTITIES["flow_arrows"] not in rec


def test_flow_as_arrows_and_nothing_optional(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    path = tmp_path / "run.rrd"
    _stream(open_viewer(ViewerConfig(every=3, flow="arrows", depth=False, jpeg_quality=0), rrd=path), 5)
    rec = recording_summary(path)
    assert rec[ENTITIES["flow_arrows"]]["frames"] == [3]
    assert "Image:buffer" in rec[ENTITIES["image"]]["components"]  # uncompressed
    for what in ("flow", "depth", "dynamic_mask", "loops", "ground_truth"):
        assert rec.get(ENTITIES[what], {}).get("frames", []) == [], what


def test_images_are_dropped_while_the_worker_is_behind(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    viewer = open_viewer(ViewerConfig(every=1, max_pending_images=2), rrd=tmp_path / "run.rrd")
    release = threading.Event()
    log_images = viewer._log_images_now
    viewer._log_images_now = lambda *a: (release.wait(10.0), log_images(*a))  # a slow worker
    viewer.on_start(None, None, range(6))
    for i in range(6):
        viewer.on_frame(_frame(i, False), None, _T(0.1 * i))
    assert viewer.dropped_images == 4  # two image frames wait; the poses are all queued
    release.set()
    viewer.close()
    rec = recording_summary(tmp_path / "run.rrd")
    assert rec[ENTITIES["image"]]["frames"] == [0, 1] and rec[ENTITIES["camera"]]["frames"] == list(range(6))


def test_missing_rerun_is_a_cemslam_error_saying_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # (import rerun raises ImportError)
    with pytest.raises(ViewerError, match=r'pip install "cemslam\[viewer\]"') as e:
        import_rerun()
    assert isinstance(e.value, CemslamError) and "\n" not in str(e.value)


def test_an_old_rerun_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", types.SimpleNamespace(__version__="0.22.1"))
    with pytest.raises(ViewerError, match=r"rerun-sdk >= 0.46, found 0.22.1"):
        import_rerun()


def test_a_viewer_that_does_not_start_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As without a display: the spawned ``rerun`` exits at once (here a stand-in on PATH; the SDK waits ~5 s)."""
    pytest.importorskip("rerun")
    (tmp_path / "rerun").write_text("#!/bin/sh\nexit 1\n")
    (tmp_path / "rerun").chmod(0o755)
    monkeypatch.setenv("PATH", str(tmp_path))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ViewerError, match=f"did not start on port {port}.*--rrd FILE") as e:
        open_viewer(ViewerConfig(port=port), spawn=True)
    assert "\n" not in str(e.value)


def test_an_unwritable_recording_is_one_line(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    (tmp_path / "file").write_text("")
    with pytest.raises(ViewerError, match="cannot write the recording"):
        open_viewer(ViewerConfig(), rrd=tmp_path / "file" / "run.rrd")
