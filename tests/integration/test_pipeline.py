"""End-to-end pipeline on synthetic sequences: loop closures only where the camera revisits, maps."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import torch

from cemslam.config import load_config
from cemslam.frontend.flow_net import FlowNet, FlowNetConfig
from cemslam.geometry.trajectory import Trajectory, read_tum, write_tum
from cemslam.slam.pipeline import run_sequence


def _there_and_back(sample_dir: Path, dst: Path, n: int = 60) -> Path:
    """The sample forward then backward (frame 2n-2-k shows frame k): the second half revisits the first."""
    dst.mkdir(parents=True)
    (dst / "rgb").mkdir()
    (dst / "depth").mkdir()
    gt = read_tum(sample_dir / "groundtruth.txt")
    names = {}
    for sub in ("rgb", "depth"):
        names[sub] = [ln.split()[1] for ln in (sample_dir / f"{sub}.txt").read_text().splitlines()
                      if ln and not ln.startswith("#")][:n]
    order = list(range(n)) + list(range(n - 2, -1, -1))
    t0 = float(gt.timestamps_s[0])
    stamps = t0 + np.arange(len(order)) / 30.0
    for sub in ("rgb", "depth"):
        lines = []
        for k, src in enumerate(order):
            name = f"{sub}/{k:04d}{Path(names[sub][src]).suffix}"
            shutil.copy(sample_dir / names[sub][src], dst / name)
            lines.append(f"{stamps[k]:.6f} {name}")
        (dst / f"{sub}.txt").write_text("\n".join(lines) + "\n")
    write_tum(dst / "groundtruth.txt", Trajectory(stamps, gt.T_world_cam[order]))
    shutil.copy(sample_dir / "calibration.txt", dst / "calibration.txt")
    return dst


def _untrained_cemnet(path: Path) -> Path:
    torch.manual_seed(0)
    cfg = FlowNetConfig()
    torch.save({"model": FlowNet(cfg).state_dict(), "step": 0,
                "config": {"model": "cemnet", "flownet": dataclasses.asdict(cfg), "width": 160, "height": 128}}, path)
    return path


@pytest.mark.parametrize("method", ["classical", "cemnet"])
def test_revisit_gets_loop_closures(sample_dir: Path, tmp_path: Path, method: str) -> None:
    seq = _there_and_back(sample_dir, tmp_path / "seq")
    overrides = ["output.plot=false"]
    if method == "cemnet":  # loop verification must work whatever the flow source (stored keyframes have no rgb)
        overrides += ["frontend.method=cemnet", f"frontend.checkpoint={_untrained_cemnet(tmp_path / 'c.pt')}"]
    result = run_sequence(seq, tmp_path / "out", load_config(None, overrides))
    loops = result.report["loop_closures"]
    assert loops, "the camera comes back over its own path: expected loop closures"
    assert all(c["j"] - c["i"] >= 30 for c in loops)
    assert result.report["backend"]["n_factors"]["loop"] == len(loops)
    m = result.report["metrics"]
    assert m["optimized"]["ate"]["rmse"] <= m["raw"]["ate"]["rmse"] + 1e-4
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["loop_closures"] == loops


def test_loop_search_in_the_background_finds_the_same_closures(sample_dir: Path, tmp_path: Path) -> None:
    """``runtime.loop_search_thread``: the closures of keyframe k enter the graph ``runtime.loop_search_lag`` keyframes
    later instead of at k. The same closures are found, the trajectory agrees to the last printed digit, and two runs
    are identical."""
    seq = _there_and_back(sample_dir, tmp_path / "seq")
    runs = {}
    for name, threaded in (("sync", False), ("thread", True), ("thread_again", True)):
        cfg = load_config(None, ["output.plot=false", f"runtime.loop_search_thread={str(threaded).lower()}"])
        runs[name] = run_sequence(seq, tmp_path / name, cfg)
    ij = {k: [(c["i"], c["j"]) for c in r.report["loop_closures"]] for k, r in runs.items()}
    assert ij["sync"] and ij["thread"] == ij["sync"] == ij["thread_again"]
    sync, thread = runs["sync"].optimized.T_world_cam, runs["thread"].optimized.T_world_cam
    assert np.abs(thread[:, :3, 3] - sync[:, :3, 3]).max() < 1e-6
    assert (tmp_path / "thread" / "trajectory_optimized.tum").read_bytes() == \
        (tmp_path / "thread_again" / "trajectory_optimized.tum").read_bytes()


def test_the_keyframe_model_in_a_worker_process(sample_dir: Path, tmp_path: Path) -> None:
    """``runtime.model_process``: the same alignments and fusions as in the tracking process; the factors enter the
    graph a keyframe later, so the trajectory moves by a hair."""
    runs = {}
    for on in (False, True):
        cfg = load_config(None, ["output.plot=false", f"runtime.model_process={str(on).lower()}"])
        runs[on] = run_sequence(sample_dir, tmp_path / str(on), cfg)
    m0, m1 = runs[False].report["model"], runs[True].report["model"]
    keys = ("alignments", "rejected", "keyframes_fused")
    assert m0["alignments"] > 0 and {k: m1[k] for k in keys} == {k: m0[k] for k in keys}
    assert m1["worker_process"] is True and "worker_process" not in m0
    assert runs[True].report["backend"]["n_factors"] == runs[False].report["backend"]["n_factors"]
    d = runs[True].optimized.T_world_cam[:, :3, 3] - runs[False].optimized.T_world_cam[:, :3, 3]
    assert np.abs(d).max() < 1e-3


def test_no_revisit_no_loop_closure_and_map(sample_dir: Path, tmp_path: Path) -> None:
    cfg = load_config(None, ["output.plot=false", "dataset.max_frames=25", "map.kind=points"])
    result = run_sequence(sample_dir, tmp_path / "out", cfg, map_path=tmp_path / "map.ply")
    assert result.report["loop_closures"] == []
    cloud = o3d.io.read_point_cloud(str(tmp_path / "map.ply"))
    assert len(cloud.points) > 1000
    pts = np.asarray(cloud.points)
    gt = read_tum(sample_dir / "groundtruth.txt")
    # The first pose is the identity in the estimate: the map lies within a few metres of the camera.
    assert np.all(np.linalg.norm(pts, axis=1) < 8.0)
    assert len(gt) == 60


def test_repeated_frames_get_interpolated_poses(sample_dir: Path, tmp_path: Path) -> None:
    """A re-sent colour image (frame 10) and a re-sent depth image (frame 16): neither is tracked, both get a pose.

    The depth repeat gets exactly the pose of the frame whose depth it carries (15); the colour repeat, whose
    depth is fresh, a pose between its neighbours, close to the ground truth at its own time.
    """
    seq = tmp_path / "seq"
    shutil.copytree(sample_dir, seq)
    for list_name, frame in (("rgb.txt", 10), ("depth.txt", 16)):
        names = [ln.split()[1] for ln in (seq / list_name).read_text().splitlines() if ln and not ln.startswith("#")]
        (seq / names[frame]).write_bytes((seq / names[frame - 1]).read_bytes())
    cfg = load_config(None, ["output.plot=false", "dataset.max_frames=24"])
    result = run_sequence(seq, tmp_path / "out", cfg)
    r = result.report
    assert r["n_frames"] == 22 and r["n_poses_written"] == 24
    assert r["repeated_frames"] == {"n": 2, "colour": 1, "depth": 1, "colour+depth": 0, "frames": [10, 16]}
    gt = read_tum(seq / "groundtruth.txt")
    for traj in (result.raw, result.optimized, read_tum(tmp_path / "out" / "trajectory_optimized.tum")):
        np.testing.assert_allclose(traj.timestamps_s, gt.timestamps_s[:24], atol=1e-6)
    opt = result.optimized
    np.testing.assert_array_equal(opt.T_world_cam[16], opt.T_world_cam[15])
    # frame 10 against the ground truth, relative to frame 9 (the estimate starts at the identity)
    T_9_10 = np.linalg.inv(opt.T_world_cam[9]) @ opt.T_world_cam[10]
    T_9_10_gt = np.linalg.inv(gt.T_world_cam[9]) @ gt.T_world_cam[10]
    assert np.linalg.norm(T_9_10[:3, 3] - T_9_10_gt[:3, 3]) < 0.25 * np.linalg.norm(T_9_10_gt[:3, 3]) + 1e-3
    assert "repeated frames: 2" in (tmp_path / "out" / "report.md").read_text()


def test_a_bounded_isam2_window_finds_the_same_loops_and_trajectory(sample_dir: Path, tmp_path: Path) -> None:
    """With a window of 4 keyframes the loops of the way back reach behind it: the full solves that handle them
    give the same closures and the same final optimum as one ISAM2 over every keyframe."""
    seq = _there_and_back(sample_dir, tmp_path / "seq")
    runs = {w: run_sequence(seq, tmp_path / f"out{w}", load_config(None, ["output.plot=false",
                                                                         f"backend.incremental_window={w}"]))
            for w in (0, 4)}
    unbounded, bounded = runs[0].report, runs[4].report
    assert unbounded["backend"]["incremental"] == {"window": 0, "restarts": 0, "full_solves": 0, "full_solve_s": 0.0,
                                                   "full_solve_max_s": 0.0}
    inc = bounded["backend"]["incremental"]
    assert 0 < inc["full_solve_max_s"] <= inc["full_solve_s"]
    assert inc["window"] == 4 and inc["restarts"] > inc["full_solves"] >= 1
    assert "rebuilt over its 4-keyframe window" in (tmp_path / "out4" / "report.md").read_text()
    assert bounded["loop_closures"] == unbounded["loop_closures"] and unbounded["loop_closures"]
    a = read_tum(tmp_path / "out0" / "trajectory_optimized.tum").T_world_cam
    b = read_tum(tmp_path / "out4" / "trajectory_optimized.tum").T_world_cam
    assert np.abs(a - b).max() < 1e-6


def test_a_long_run_starts_the_model_worker_before_the_input_checks(sample_dir: Path, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """From `EARLY_WORKER_MIN_FRAMES` frames the keyframe model's worker is started before the input checks (below,
    at the first frame); the run is the same either way, and a failure in the checks stops the worker."""
    from cemslam.slam import pipeline
    from cemslam.slam.tracker import Tracker

    calls: list[str] = []
    trackers: list[Tracker] = []
    start, checks = Tracker.start_workers, pipeline.run_input_checks

    def start_workers(self: Tracker) -> None:
        calls.append("start")
        trackers.append(self)
        start(self)

    monkeypatch.setattr(Tracker, "start_workers", start_workers)
    monkeypatch.setattr(pipeline, "run_input_checks", lambda *a: calls.append("checks") or checks(*a))
    cfg = load_config(None, ["output.plot=false", "dataset.max_frames=30", "model.min_width=100"])
    runs = {}
    for threshold in (1000, 30):
        calls.clear()
        monkeypatch.setattr(pipeline, "EARLY_WORKER_MIN_FRAMES", threshold)
        runs[threshold] = run_sequence(sample_dir, tmp_path / str(threshold), cfg)
        assert calls == (["checks"] if threshold > 30 else ["start", "checks"])
    assert runs[30].report["model"]["worker_process"] is True and runs[30].report["model"]["keyframes_fused"] > 0
    np.testing.assert_array_equal(runs[30].optimized.T_world_cam, runs[1000].optimized.T_world_cam)

    def failing(*a: object) -> None:
        raise RuntimeError("checks failed")

    monkeypatch.setattr(pipeline, "run_input_checks", failing)
    with pytest.raises(RuntimeError, match="checks failed"):
        run_sequence(sample_dir, tmp_path / "failed", cfg)
    assert trackers[-1].model_factors.process is None  # (stopped)


def test_jpeg_colour_is_decoded_at_the_working_size_for_tracking_and_loop_verification(
        sample_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from cemslam.io.tum import TumSequence

    seq_dir = _there_and_back(sample_dir, tmp_path / "seq")  # (the sample's colour images are JPEG)
    factors: list[int] = []
    decode = TumSequence._decode

    def recording(self, i, rgb_data, depth_data, colour_factor=1):  # noqa: ANN001, ANN202
        factors.append(colour_factor)
        return decode(self, i, rgb_data, depth_data, colour_factor)

    monkeypatch.setattr(TumSequence, "_decode", recording)
    # (loops.keep_images 2: the verification reads the old keyframes again)
    cfg = load_config(None, ["output.plot=false", "frontend.max_width=160", "loops.keep_images=2"])
    result = run_sequence(seq_dir, tmp_path / "out", cfg)
    n = result.report["n_frames"]
    assert n == 119 and result.report["loop_closures"]
    # The input checks read a few frames in full first; then every tracked frame, and each keyframe the loop
    # verification reads again, at half size (160 of 320 pixels).
    first = factors.index(2)
    assert set(factors[:first]) == {1} and set(factors[first:]) == {2} and len(factors) - first > n
    m = result.report["metrics"]
    assert m["optimized"]["ate"]["rmse"] < 0.02
