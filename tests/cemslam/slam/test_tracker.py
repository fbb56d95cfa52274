"""Tracker: a covered lens (black frames) is bridged as one gap; re-anchoring; frame order; release."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cemslam.config import load_config
from cemslam.geometry.lie import se3_inv
from cemslam.io.tum import TumSequence
from cemslam.slam.tracker import Tracker

FAST = ["model.enabled=false", "loops.enabled=false"]


@pytest.fixture(scope="module")
def tracked(sample_dir: Path) -> Tracker:
    """Frames 0-7 of the sample, frames 3 and 4 black (a covered lens)."""
    cfg = load_config(None, FAST)
    seq = TumSequence(sample_dir, cfg.dataset)
    K = seq.intrinsics.as_array()
    tracker = Tracker(cfg)
    for k in range(8):
        f = seq.frame(k)
        rgb = np.zeros_like(f.rgb) if k in (3, 4) else f.rgb
        tracker.add_frame(rgb, f.depth_m, K, f.timestamp_s)
    return tracker


def test_black_frames_are_one_gap(tracked: Tracker) -> None:
    # Pairs (2, 3), (3, 4) and (4, 5) each hold a black image: frames 3-5 are bridged, (5, 6) tracks again.
    assert tracked.failures == 3
    assert tracked.gaps == [{"first_frame": 3, "last_frame": 5, "reason": "current image 3 is uniform "
                             "(grey std 0.00 < 2.0)"}]
    assert tracked.edges.count("bridge") == 3 and tracked.edges.count("odometry") == 4
    assert not tracked.tracking_loss.lost
    assert 5 in tracked.keyframe_indices  # re-anchored: the reference frame of the first good pair
    assert len(tracked.timestamps_s) == len(tracked.T_world_cam_raw) == len(tracked.T_world_cam_est) == 8


def test_bridge_continues_at_constant_velocity(tracked: Tracker) -> None:
    raw = tracked.T_world_cam_raw
    T_1_2 = se3_inv(raw[1]) @ raw[2]  # the last good motion before the gap
    for k in (3, 4, 5):
        np.testing.assert_allclose(raw[k], raw[k - 1] @ T_1_2, atol=1e-9)


def test_frames_in_order_and_no_frame_after_release(sample_dir: Path) -> None:
    cfg = load_config(None, FAST)
    seq = TumSequence(sample_dir, cfg.dataset)
    tracker = Tracker(cfg)
    f = seq.frame(0)
    cur = tracker.odometry.prepare(f.rgb, f.depth_m, seq.intrinsics.as_array(), 1, f.timestamp_s)
    with pytest.raises(ValueError, match="expected index 0, got 1"):
        tracker.add_prepared(cur)
    tracker.add_frame(f.rgb, f.depth_m, seq.intrinsics.as_array(), f.timestamp_s)
    tracker.release_tracking_state()
    assert tracker.loop_detector is None and len(tracker.edges) == 0
    with pytest.raises(RuntimeError, match="released"):
        tracker.add_frame(f.rgb, f.depth_m, seq.intrinsics.as_array(), f.timestamp_s + 0.1)


def test_an_estimate_faster_than_max_speed_is_bridged(sample_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``tracking_loss.max_speed_mps``: the front end says the camera moved 1 m between frames 3 and 4 (30 m/s at
    the sample's 30 frames/s) and calls it good: the pair is lost and bridged with the last good motion, and
    tracking goes on from frame 5."""
    cfg = load_config(None, FAST)
    seq = TumSequence(sample_dir, cfg.dataset)
    K = seq.intrinsics.as_array()
    tracker = Tracker(cfg)
    orig = type(tracker.odometry).track

    def jump_at_4(self, ref, cur, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        odo = orig(self, ref, cur, *args, **kwargs)
        if cur.index == 4:
            odo.T_ref_cur = odo.T_ref_cur.copy()
            odo.T_ref_cur[0, 3] += 1.0
        return odo

    monkeypatch.setattr(type(tracker.odometry), "track", jump_at_4)
    for k in range(7):
        f = seq.frame(k)
        tracker.add_frame(f.rgb, f.depth_m, K, f.timestamp_s)
    (gap,) = tracker.gaps
    assert (gap["first_frame"], gap["last_frame"]) == (4, 4)
    assert "m/s (tracking_loss.max_speed_mps 3)" in gap["reason"]
    raw = tracker.T_world_cam_raw
    np.testing.assert_allclose(raw[4], raw[3] @ (se3_inv(raw[2]) @ raw[3]), atol=1e-9)
    assert tracker.edges.count("bridge") == 1 and tracker.edges.count("odometry") == 5
