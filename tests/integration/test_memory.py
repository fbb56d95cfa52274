"""Long runs: the tracker's memory is bounded by its config (no per-frame growth beyond a small bound).

A low-resolution synthetic sequence is tracked frame by frame; Python-side allocations (numpy included)
are traced with tracemalloc between an early and the last frame, and the structures that hold GTSAM's
memory (graph variables) and images (loop detector) are checked against their configured bounds.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from cemslam.config import load_config
from cemslam.io.tum import TumSequence
from cemslam.slam.stream import prepared_stream
from cemslam.slam.tracker import Tracker
from cemslam.synth import SynthConfig, generate_sequence

N_FRAMES = 240
WARMUP = 80


@pytest.fixture(scope="module")
def long_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("long") / "seq",
                             SynthConfig(n_frames=N_FRAMES, width=128, height=96, seed=10))


def _track(seq_dir: Path, overrides: list[str], monkeypatch: pytest.MonkeyPatch) -> tuple[Tracker, float]:
    """Track the whole sequence; return the tracker and the traced growth (bytes) from WARMUP to the end."""
    cfg = load_config(None, ["runtime.prefetch_frames=0", *overrides])
    seq = TumSequence(seq_dir, cfg.dataset)
    K = seq.intrinsics.as_array()
    monkeypatch.setattr(Tracker, "EDGE_WINDOW", 20)

    def load(k: int):
        f = seq.frame(k)
        return f.rgb, f.depth_m, K

    tracker = Tracker(cfg, frame_loader=load)
    tracemalloc.start()
    try:
        start = 0
        for cur, flow in prepared_stream(seq, tracker.odometry, K, 0):
            tracker.add_prepared(cur, flow)
            if cur.index == WARMUP:
                del cur, flow
                start = tracemalloc.get_traced_memory()[0]
        end = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    return tracker, float(end - start)


def test_memory_bounded_by_config(long_seq: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    tracker, growth = _track(long_seq, ["loops.max_keyframes=6", "loops.keep_images=3"], monkeypatch)
    per_frame = growth / (N_FRAMES - 1 - WARMUP)
    # Per frame: timestamp, raw and estimated pose (~0.5 KB) and the graph's compact segment store (~0.6 KB).
    assert per_frame < 1500, f"{per_frame:.0f} bytes per frame"
    det = tracker.loop_detector
    assert det is not None and len(det) <= 6
    assert sum(r.gray is not None for r in det.keyframes.values()) <= 3
    assert all(r.points_cam is not None for r in det.keyframes.values())
    assert len(tracker.edges) <= 20
    # Only keyframes are GTSAM variables; the frames between them are marginalised.
    assert tracker.graph.incremental_estimate()  # ISAM2 holds the keyframes
    assert tracker.graph.last_stats["n_graph_poses"] <= len(tracker.keyframe_indices) + 12
    assert len(tracker.keyframe_indices) < N_FRAMES / 2
    # finish() frees what only tracking needs (before the final batch); the results stay.
    optimized = tracker.finish()
    assert sorted(optimized) == list(range(N_FRAMES))
    assert tracker.loop_detector is None and len(tracker.edges) == 0 and tracker.edges.count("odometry") > 0
    assert tracker.graph.incremental_estimate() == {}  # ISAM2 freed
    with pytest.raises(RuntimeError, match="released"):
        tracker.add_frame(np.zeros((96, 128, 3), np.uint8), np.ones((96, 128), np.float32),
                          np.array([100.0, 100.0, 64.0, 48.0]), 1e9)


def test_every_frame_a_variable_without_marginalisation(long_seq: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The bound above comes from the marginalisation: without it the graph holds every frame."""
    tracker, _ = _track(long_seq, ["backend.marginalize_frames=false", "dataset.max_frames=100"], monkeypatch)
    tracker.graph.incremental_estimate()
    assert tracker.graph.last_stats["n_graph_poses"] == len(tracker.timestamps_s)
