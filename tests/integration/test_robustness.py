"""Tracking loss (blackout, whip pan, zero depth, NaN estimates), interrupted runs and unwritable outputs."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.cli import main
from cemslam.config import load_config
from cemslam.errors import CemslamError, DatasetError, OutputError
from cemslam.frontend.odometry import RgbdOdometry
from cemslam.geometry.lie import rotation_angle_deg, se3_inv
from cemslam.geometry.trajectory import Trajectory, read_tum
from cemslam.io.tum import TumSequence
from cemslam.slam.outputs import PARTIAL_FILES
from cemslam.slam.pipeline import run_sequence
from cemslam.slam.stream import prepared_stream
from cemslam.slam.tracker import Tracker
from cemslam.synth import SynthConfig, generate_sequence

CopySample = Callable[[Path, int], Path]  # the conftest fixture `copy_sample`

N = 70
BLACKOUT = (20, 30)  # frames 20..29 black, zero depth
WHIP = (45, 51)  # frames 45..50 pan up to 90 deg away and back
SYNTH = {"width": 160, "height": 120, "n_frames": N, "seed": 2, "depth_noise_m": 0.003}
FAST = ["output.plot=false", "output.keyframe_marginals=false"]


def _good_pairs(delta: int, margin: int = 1) -> list[tuple[int, int]]:
    """Pairs (i, i + delta) whose frames all lie outside the blackout and the whip pan (widened by ``margin``)."""
    bad = set(range(BLACKOUT[0] - margin, BLACKOUT[1] + margin + 1)) | set(range(WHIP[0] - margin, WHIP[1] + margin + 1))
    return [(i, i + delta) for i in range(N - delta) if not bad.intersection(range(i, i + delta + 1))]


def _rpe_rmse(est: Trajectory, gt: Trajectory, pairs: list[tuple[int, int]]) -> tuple[float, float]:
    """RPE translation (m) and rotation (deg) RMSE over the given index pairs (same timestamps in both)."""
    np.testing.assert_allclose(est.timestamps_s, gt.timestamps_s, atol=1e-6)
    t, r = [], []
    for i, j in pairs:
        E = se3_inv(se3_inv(gt.T_world_cam[i]) @ gt.T_world_cam[j]) @ (se3_inv(est.T_world_cam[i]) @ est.T_world_cam[j])
        t.append(np.linalg.norm(E[:3, 3]))
        r.append(rotation_angle_deg(E[:3, :3]))
    return float(np.sqrt(np.mean(np.square(t)))), float(np.sqrt(np.mean(np.square(r))))


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The same synthetic trajectory, clean and with a blackout + whip pan, each run through the pipeline."""
    root = tmp_path_factory.mktemp("robust")
    clean = generate_sequence(root / "clean", SynthConfig(**SYNTH))
    dist = generate_sequence(root / "dist", SynthConfig(**SYNTH, blackout=BLACKOUT, whip_pan=WHIP))
    cfg = load_config(None, FAST)
    return {"clean": run_sequence(clean, root / "out_clean", cfg), "dist": run_sequence(dist, root / "out_dist", cfg),
            "gt": read_tum(clean / "groundtruth.txt"), "gt_dist": read_tum(dist / "groundtruth.txt"),
            "out_dist": root / "out_dist", "dist_dir": dist}


def test_synth_blackout_and_whip_pan_frames(runs: dict) -> None:
    """Blackout frames are black with zero depth; the whip pan turns the camera by up to 90 deg, then rejoins."""
    seq = TumSequence(runs["dist_dir"])
    for i in (BLACKOUT[0], BLACKOUT[1] - 1):
        f = seq.frame(i)
        assert not f.rgb.any() and not f.depth_m.any()
    assert seq.frame(BLACKOUT[1]).rgb.std() > 10 and (seq.frame(BLACKOUT[1]).depth_m > 0).mean() > 0.9
    gt, gtd = runs["gt"].T_world_cam, runs["gt_dist"].T_world_cam
    outside = [i for i in range(N) if not WHIP[0] <= i < WHIP[1]]
    np.testing.assert_allclose(gtd[outside], gt[outside], atol=1e-8)
    angles = [rotation_angle_deg(gt[i, :3, :3].T @ gtd[i, :3, :3]) for i in range(*WHIP)]
    assert 80 < max(angles) <= 90 and np.allclose(gt[WHIP[0]:WHIP[1], :3, 3], gtd[WHIP[0]:WHIP[1], :3, 3])


def test_blackout_and_whip_pan_complete_with_gaps_in_the_report(runs: dict) -> None:
    res = runs["dist"]
    assert len(res.raw) == len(res.optimized) == N
    assert np.all(np.isfinite(res.raw.T_world_cam)) and np.all(np.isfinite(res.optimized.T_world_cam))
    gaps = res.report["tracking_gaps"]
    covered = {i for g in gaps for i in range(g["first_frame"], g["last_frame"] + 1)}
    # Every blackout frame (and the first frame after it, tracked from a black one) is bridged...
    assert set(range(BLACKOUT[0], BLACKOUT[1] + 1)) <= covered
    assert any("uniform" in g["reason"] for g in gaps)
    # ...the whip pan loses tracking too, and nothing outside the disturbances is lost.
    assert covered & set(range(*WHIP))
    assert covered <= set(range(BLACKOUT[0], BLACKOUT[1] + 1)) | set(range(WHIP[0], WHIP[1] + 1))
    assert res.report["frontend"]["failures"] == len(covered)
    assert res.report["backend"]["n_factors"]["bridge"] == len(covered)
    assert runs["clean"].report["tracking_gaps"] == [] and runs["clean"].report["frontend"]["failures"] == 0
    saved = json.loads((runs["out_dist"] / "report.json").read_text())
    assert saved["tracking_gaps"] == json.loads(json.dumps(gaps))
    md = (runs["out_dist"] / "report.md").read_text()
    assert f"tracking gaps: {len(gaps)}" in md and f"frames {BLACKOUT[0]}-" in md


@pytest.mark.parametrize("delta", [1, 10])
@pytest.mark.parametrize("which", ["raw", "optimized"])
def test_good_stretches_as_accurate_as_a_clean_run(runs: dict, which: str, delta: int) -> None:
    """RPE on the frames away from the blackout and the whip pan within 20% of the clean run's."""
    pairs = _good_pairs(delta)
    assert len(pairs) >= 15
    t_clean, r_clean = _rpe_rmse(getattr(runs["clean"], which), runs["gt"], pairs)
    t_dist, r_dist = _rpe_rmse(getattr(runs["dist"], which), runs["gt_dist"], pairs)
    assert t_clean < 0.01 and r_clean < 0.5  # the clean run itself is accurate
    assert t_dist <= 1.2 * t_clean, (t_dist, t_clean)
    assert r_dist <= 1.2 * r_clean, (r_dist, r_clean)


@pytest.mark.parametrize(("blackout", "gap"), [((0, 5), (1, 5)), ((8, 12), (8, 11)), ((0, 12), (1, 11))])
def test_blackout_at_the_start_the_end_or_everywhere(tmp_path: Path, blackout: tuple[int, int],
                                                     gap: tuple[int, int]) -> None:
    """The run completes and writes its outputs even when it starts, ends or stays black."""
    seq = generate_sequence(tmp_path / "s", SynthConfig(width=160, height=120, n_frames=12, seed=1, blackout=blackout))
    res = run_sequence(seq, tmp_path / "out", load_config(None, ["output.plot=false"]))
    (g,) = res.report["tracking_gaps"]
    assert (g["first_frame"], g["last_frame"]) == gap
    assert np.all(np.isfinite(res.optimized.T_world_cam))
    assert len(read_tum(tmp_path / "out" / "trajectory_optimized.tum")) == 12
    if blackout == (0, 12):  # nothing was ever tracked: no alignment possible, said in the report
        assert res.report["metrics"] is None and "cannot align" in res.report["metrics_error"]
        assert "No accuracy metrics" in (tmp_path / "out" / "report.md").read_text()
    else:
        assert res.report["metrics"]["optimized"]["ate"]["rmse"] < 0.1


def test_black_frames_without_the_uniform_image_check(tmp_path: Path) -> None:
    """With tracking_loss.min_image_std=0 the front end itself meets the black frames (zero depth, no
    texture): its failures (including singular systems) are bridged and the run completes."""
    seq = generate_sequence(tmp_path / "s", SynthConfig(width=160, height=120, n_frames=14, seed=1, blackout=(4, 8)))
    res = run_sequence(seq, tmp_path / "out", load_config(None, FAST + ["tracking_loss.min_image_std=0"]))
    covered = {i for g in res.report["tracking_gaps"] for i in range(g["first_frame"], g["last_frame"] + 1)}
    assert set(range(5, 9)) <= covered <= set(range(4, 9))  # pairs from a black frame cannot be tracked
    assert np.all(np.isfinite(res.optimized.T_world_cam))


def _tracker_on(seq_dir: Path, overrides: list[str] | None = None) -> Tracker:
    cfg = load_config(None, FAST + (overrides or []))
    seq = TumSequence(seq_dir, cfg.dataset)
    tracker = Tracker(cfg)
    for cur, flow in prepared_stream(seq, tracker.odometry, seq.intrinsics.as_array(), 0):
        tracker.add_prepared(cur, flow)
    return tracker


def test_reanchor_nothing_is_tracked_across_a_gap(runs: dict) -> None:
    """No keyframe edge spans a gap; the frame before the first good pair after a gap is a keyframe."""
    tracker = _tracker_on(runs["dist_dir"])
    assert tracker.gaps
    for g in tracker.gaps:
        a, b = g["first_frame"], g["last_frame"]
        assert b in tracker.keyframe_indices  # re-anchored at the last bridged frame (its pair onward is good)
        for e in tracker.edges:
            assert not (e.i < a and e.j > b), f"edge {e.i}-{e.j} ({e.kind}) crosses the gap {a}-{b}"
        kinds = {e.kind for e in tracker.edges if a <= e.j <= b}
        assert kinds == {"bridge"}
    for e in tracker.edges:
        assert np.all(np.isfinite(e.odometry.T_ref_cur)) and np.all(np.isfinite(e.odometry.cov_v_omega))


def test_identity_bridge(runs: dict) -> None:
    tracker = _tracker_on(runs["dist_dir"], ["tracking_loss.bridge=identity", "dataset.max_frames=26"])
    bridges = [e for e in tracker.edges if e.kind == "bridge"]
    assert bridges and all(np.array_equal(e.odometry.T_ref_cur, np.eye(4)) for e in bridges)
    sig = np.sqrt(np.diag(bridges[0].odometry.cov_v_omega))
    np.testing.assert_allclose(sig, [0.5] * 3 + [np.radians(30.0)] * 3)


def _depth_files(seq: Path) -> list[Path]:
    return [seq / ln.split()[1] for ln in (seq / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]


def test_all_zero_depth_frames_are_bridged(copy_sample: CopySample, tmp_path: Path) -> None:
    """Frames 8-10 have no depth at all: the run completes, the pairs from them are bridged, no NaN anywhere."""
    seq = copy_sample(tmp_path / "seq", 18)
    depth = _depth_files(seq)
    for i in (8, 9, 10):
        assert cv2.imwrite(str(depth[i]), np.zeros((240, 320), np.uint16))
    res = run_sequence(seq, tmp_path / "out", load_config(None, FAST))
    (gap,) = res.report["tracking_gaps"]
    assert gap["first_frame"] in (8, 9) and gap["last_frame"] == 11  # pairs (8, 9)..(10, 11) start from no depth
    assert "points with valid depth" in gap["reason"] or "too few" in gap["reason"]
    assert np.all(np.isfinite(res.optimized.T_world_cam))
    m = res.report["metrics"]["optimized"]
    assert np.isfinite(m["ate"]["rmse"]) and m["ate"]["rmse"] < 0.1


def test_nan_estimate_never_reaches_the_graph(copy_sample: CopySample,
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A front-end result with NaNs but ok=True (a numerical bug) is treated as a tracking failure."""
    seq = copy_sample(tmp_path / "seq", 10)
    orig = RgbdOdometry.track_with_flow

    def nan_at_5(self, ref, cur, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        odo = orig(self, ref, cur, *args, **kwargs)
        if cur.index == 5:
            odo.T_ref_cur = np.full((4, 4), np.nan)
        return odo

    monkeypatch.setattr(RgbdOdometry, "track_with_flow", nan_at_5)
    res = run_sequence(seq, tmp_path / "out", load_config(None, FAST))
    (gap,) = res.report["tracking_gaps"]
    assert (gap["first_frame"], gap["last_frame"], gap["reason"]) == (5, 5, "non-finite estimate")
    assert np.all(np.isfinite(res.raw.T_world_cam)) and np.all(np.isfinite(res.optimized.T_world_cam))


# --------------------------------------------------------------------------------------------------
# Interrupted runs


def _snapshot(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def _fail_at(monkeypatch: pytest.MonkeyPatch, frame: int, exc: BaseException) -> None:
    """Make `Tracker.add_prepared` raise ``exc`` when it gets frame ``frame``."""
    orig = Tracker.add_prepared

    def add(self, cur, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        if cur.index == frame:
            raise exc
        return orig(self, cur, *args, **kwargs)

    monkeypatch.setattr(Tracker, "add_prepared", add)


@pytest.mark.parametrize("prefetch", [0, 3])
def test_crash_keeps_earlier_outputs_and_saves_the_partial_trajectory(
    copy_sample: CopySample, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, prefetch: int
) -> None:
    seq = copy_sample(tmp_path / "seq", 12)
    out = tmp_path / "out"
    cfg = load_config(None, FAST + [f"runtime.prefetch_frames={prefetch}"])
    run_sequence(seq, out, cfg)
    before = _snapshot(out)
    assert set(before) == {"trajectory_raw.tum", "trajectory_optimized.tum", "report.json", "report.md", "config.toml"}

    with monkeypatch.context() as mp:
        _fail_at(mp, 7, RuntimeError("boom"))
        with pytest.raises(RuntimeError, match="boom") as e:
            run_sequence(seq, out, cfg)
    assert "partial trajectory saved" in " ".join(getattr(e.value, "__notes__", []))
    after = _snapshot(out)
    for name, data in before.items():
        assert after[name] == data, f"{name} of the earlier complete run changed"
    assert set(after) - set(before) == set(PARTIAL_FILES)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no staging or temporary files left
    raw = read_tum(out / "trajectory_raw.partial.tum")
    online = read_tum(out / "trajectory_online.partial.tum")
    full = read_tum(out / "trajectory_raw.tum")
    assert len(raw) == len(online) == 7
    np.testing.assert_allclose(raw.T_world_cam, full.T_world_cam[:7], atol=1e-6)
    assert "PARTIAL" in (out / "trajectory_raw.partial.tum").read_text().splitlines()[0]
    info = json.loads((out / "report.partial.json").read_text())
    assert info["reason"] == "RuntimeError: boom"
    assert (info["frames_tracked"], info["n_frames_in_sequence"], info["last_frame"]) == (7, 12, 6)

    # A later complete run replaces the outputs and removes the stale partial files.
    run_sequence(seq, out, cfg)
    assert set(_snapshot(out)) == set(before)


def test_ctrl_c_prints_one_line_and_exits_130(copy_sample: CopySample, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    seq = copy_sample(tmp_path / "seq", 10)
    out = tmp_path / "out"
    _fail_at(monkeypatch, 4, KeyboardInterrupt())
    rc = main(["run", str(seq), "--out", str(out), "-q", "--set", "output.plot=false"])
    err = capsys.readouterr().err.strip()
    assert rc == 130
    assert err == (f"cemslam: interrupted: stopped at frame 3 (4 of 10 frames tracked); partial trajectory saved to "
                   f"{out / 'trajectory_raw.partial.tum'}")
    assert len(read_tum(out / "trajectory_raw.partial.tum")) == 4
    assert json.loads((out / "report.partial.json").read_text())["reason"] == "interrupted (Ctrl-C)"
    assert not (out / "trajectory_raw.tum").exists()


# The child's SIGINT handler is Python's own (KeyboardInterrupt) whatever the test runner inherited: a runner
# started in the background by a non-interactive shell (``bash .ci/run &``) has SIGINT ignored, its children too,
# and Python keeps an inherited SIG_IGN. (A launcher instead of ``preexec_fn``, which is unsafe with threads.)
_CLI_WITH_SIGINT = ("import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
                    "runpy.run_module('cemslam.cli', run_name='__main__', alter_sys=True)")
_TRACKED = re.compile(r"tracking:.*?\b(\d+)/(\d+)\b")  # tqdm's progress line, e.g. "tracking:  5%|..| 3/60 [..]"


def test_real_sigint_in_a_subprocess(sample_dir: Path, tmp_path: Path) -> None:
    """An actual SIGINT to ``cemslam run`` (prefetch thread running) once it has tracked a few frames: exit 130,
    one line, partial saved with at least those frames."""
    out = tmp_path / "out"
    # Slowed down (many refinement iterations per frame) so tracking is still running when the signal arrives.
    slow = ["--set", "frontend.photometric_iterations=150", "--set", "frontend.tol=1e-12"]
    p = subprocess.Popen([sys.executable, "-c", _CLI_WITH_SIGINT, "run", str(sample_dir), "--out", str(out), *slow],
                         stderr=subprocess.PIPE, text=True)  # (text mode reads tqdm's "\r" updates as lines)
    assert p.stderr is not None
    seen = []
    tracked = 0
    for line in p.stderr:  # the progress bar: signal once 3 frames are tracked (not after a sleep: load varies)
        seen.append(line)
        m = _TRACKED.search(line)
        if m and int(m.group(1)) >= 3:
            tracked = int(m.group(1))
            break
    assert tracked, "".join(seen)  # the run ended before tracking 3 frames
    p.send_signal(signal.SIGINT)
    rest = p.stderr.read()
    assert p.wait(timeout=60) == 130, rest
    assert "Traceback" not in rest
    (line,) = [ln for ln in rest.splitlines() if ln.startswith("cemslam: interrupted")]
    assert "partial trajectory saved to" in line
    n = len(read_tum(out / "trajectory_raw.partial.tum"))
    assert tracked <= n < 60 and json.loads((out / "report.partial.json").read_text())["frames_tracked"] == n


def test_bad_stretch_mid_run_is_one_line_with_the_partial(copy_sample: CopySample, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Unreadable frames 6-8 with max_consecutive_bad_frames=3: exit 1, one line naming the frames and the partial."""
    seq = copy_sample(tmp_path / "seq", 12)
    for p in _depth_files(seq)[6:9]:
        p.write_bytes(b"")
    out = tmp_path / "out"
    rc = main(["run", str(seq), "--out", str(out), "-q", "--set", "dataset.max_consecutive_bad_frames=3"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err
    assert err.startswith("cemslam: error: frames 6-8: 3 bad frames in a row") and "empty depth file" in err
    assert err.endswith(f"(stopped at frame 5 (6 of 12 frames tracked); partial trajectory saved to "
                        f"{out / 'trajectory_raw.partial.tum'})")
    info = json.loads((out / "report.partial.json").read_text())
    assert [s["frame"] for s in info["skipped_frames"]] == [6, 7, 8]


def test_frame_source_error_in_the_prefetch_thread(copy_sample: CopySample, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """An error raised while reading frame 5 in the worker thread reaches the caller, after frames 0-4 are saved."""
    seq = copy_sample(tmp_path / "seq", 10)
    orig = TumSequence._frame_bytes

    def frame_bytes(self, i):  # noqa: ANN001, ANN202
        if i == 5:
            raise DatasetError("disk went away")
        return orig(self, i)

    monkeypatch.setattr(TumSequence, "_frame_bytes", frame_bytes)
    with pytest.raises(DatasetError, match="disk went away") as e:
        run_sequence(seq, tmp_path / "out", load_config(None, FAST + ["runtime.prefetch_frames=3"]))
    assert "(5 of 10 frames tracked)" in e.value.partial_message
    assert len(read_tum(tmp_path / "out" / "trajectory_raw.partial.tum")) == 5


# --------------------------------------------------------------------------------------------------
# Unwritable outputs: checked before tracking starts


def _no_tracking(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError("tracking started although the outputs cannot be written")

    monkeypatch.setattr(Tracker, "add_prepared", fail)


def test_output_folder_is_a_file(sample_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    _no_tracking(monkeypatch)
    out = tmp_path / "out"
    out.write_text("I am a file")
    rc = main(["run", str(sample_dir), "--out", str(out), "-q"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err
    assert err.startswith(f"cemslam: error: {out}: cannot write to the output folder") and "choose another --out" in err
    with pytest.raises(OutputError):
        run_sequence(sample_dir, out / "sub", load_config(None, FAST))


def test_output_folder_not_writable(sample_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A permission error (simulated: the tests may run as root) is an OutputError before tracking."""
    _no_tracking(monkeypatch)

    def denied(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkdtemp", denied)
    with pytest.raises(OutputError, match=r"cannot write to the output folder \(Permission denied\)"):
        run_sequence(sample_dir, tmp_path / "out", load_config(None, FAST))


def test_map_path_not_writable(sample_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _no_tracking(monkeypatch)
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OutputError, match="map"):
        run_sequence(sample_dir, tmp_path / "out", load_config(None, FAST), map_path=blocker / "map.ply")
    (tmp_path / "adir.ply").mkdir()
    with pytest.raises(OutputError, match="map"):
        run_sequence(sample_dir, tmp_path / "out", load_config(None, FAST), map_path=tmp_path / "adir.ply")


@pytest.mark.parametrize(("intrinsics", "pattern"), [("nan 292.5 160 120", "finite"),
                                                      ("-292.5 292.5 160 120", "focal lengths must be > 0")])
def test_bad_intrinsics_on_the_command_line(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            intrinsics: str, pattern: str) -> None:
    rc = main(["run", str(sample_dir), "--out", str(tmp_path / "o"), "-q", "--intrinsics", intrinsics])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and "dataset.intrinsics" in err and pattern in err


def test_output_error_is_a_cemslam_error() -> None:
    assert issubclass(OutputError, CemslamError)
    assert os.path.basename("trajectory_raw.partial.tum") in PARTIAL_FILES


def test_after_a_whip_pan_the_run_finds_its_way_back_to_the_map(tmp_path: Path) -> None:
    """A fast whip pan (frames 60-74, 320x240, 1 m/s) loses tracking twice, and the bridge across the gaps gets the
    heading wrong. The keyframes after the gaps are matched against those before (``loops.relocalize_keyframes``),
    whatever the estimate says: a closure ties the two sides and the optimized ATE is a fraction of what it is
    without that search (measured: 0.011 against 0.077 m)."""
    seq = generate_sequence(tmp_path / "s", SynthConfig(width=320, height=240, n_frames=100, seed=415,
                                                        mean_speed_mps=1.0, depth_noise_m=0.003, whip_pan=(60, 75)))
    res = {}
    for name, n in (("relocalize", 5), ("off", 0)):
        res[name] = run_sequence(seq, tmp_path / name, load_config(None, FAST + [f"loops.relocalize_keyframes={n}"]))
    gaps = res["relocalize"].report["tracking_gaps"]
    assert gaps and all(60 <= g["first_frame"] <= g["last_frame"] <= 75 for g in gaps)
    first = min(g["first_frame"] for g in gaps)
    last = max(g["last_frame"] for g in gaps)
    across = [(c["i"], c["j"]) for c in res["relocalize"].report["loop_closures"] if c["i"] < first and c["j"] > last]
    assert across
    assert not [c for c in res["off"].report["loop_closures"] if c["i"] < first and c["j"] > last]
    ate = {k: r.report["metrics"]["optimized"]["ate"]["rmse"] for k, r in res.items()}
    assert ate["relocalize"] < 0.02 and ate["relocalize"] < 0.5 * ate["off"], ate


def test_a_small_isam2_window_with_tracking_gaps_and_loops(tmp_path: Path) -> None:
    """Loops behind a 4-keyframe window after a whip pan: the full solves have weak bridging factors beside stiff
    edges (where an undamped Cholesky solve reports an indeterminate system); the run completes like one ISAM2."""
    seq = generate_sequence(tmp_path / "seq", SynthConfig(width=160, height=120, n_frames=200, seed=415,
                                                          mean_speed_mps=1.0, whip_pan=(60, 75), depth_noise_m=0.003))
    res = {w: run_sequence(seq, tmp_path / f"out{w}", load_config(None, [*FAST, "model.min_width=100",
                                                                         f"backend.incremental_window={w}"]))
           for w in (0, 4)}
    bounded = res[4].report
    assert bounded["tracking_gaps"] and bounded["loop_closures"]
    assert bounded["backend"]["incremental"]["full_solves"] >= 1
    assert bounded["loop_closures"] == res[0].report["loop_closures"]
    ate = [r.report["metrics"]["optimized"]["ate"]["rmse"] for r in (res[0], res[4])]
    assert abs(ate[1] - ate[0]) < 0.01 * ate[0], ate
