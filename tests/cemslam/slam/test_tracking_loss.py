"""Tracking loss: uniform images are untrackable; bridging measurements; gaps opened, extended and closed."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.config import TrackingLossConfig
from cemslam.frontend.odometry import PreparedFrame
from cemslam.geometry.lie import se3_exp
from cemslam.slam.tracking_loss import TrackingLoss, gaps_report


def _frame(index: int, std: float) -> PreparedFrame:
    """A 20 x 30 frame whose grey levels have exactly standard deviation ``std`` (alternating columns)."""
    gray = np.full((20, 30), 100.0)
    gray[:, ::2] += std
    gray[:, 1::2] -= std
    return PreparedFrame(gray.astype(np.float32), np.ones((20, 30), np.float32), np.array([30.0, 30, 15, 10]),
                         index=index, timestamp_s=10.0 + index)


def test_uniform_images_are_untrackable() -> None:
    loss = TrackingLoss(TrackingLossConfig(min_image_std=2.0))
    assert loss.untrackable(_frame(0, 5.0), _frame(1, 5.0)) is None
    assert loss.untrackable(_frame(0, 2.0), _frame(1, 2.0)) is None  # exactly the threshold: trackable
    why = loss.untrackable(_frame(0, 5.0), _frame(1, 0.0))
    assert why == "current image 1 is uniform (grey std 0.00 < 2.0)"
    assert loss.untrackable(_frame(3, 1.0), _frame(4, 0.0)).startswith("reference image 3 is uniform")
    nan = _frame(5, 5.0)
    nan.gray[0, 0] = np.nan  # a NaN std is not >= the threshold either
    assert loss.untrackable(nan, _frame(6, 5.0)).startswith("reference image 5")


def test_an_estimate_faster_than_max_speed_is_implausible() -> None:
    """Frames 1 s apart (`_frame`): 2.9 m is believable at 3 m/s, 3.1 m is not; no limit at 0; no time, no test."""
    loss = TrackingLoss(TrackingLossConfig(max_speed_mps=3.0))
    a, b = _frame(0, 5.0), _frame(1, 5.0)
    assert loss.implausible(a, b, se3_exp(np.array([2.9, 0.0, 0.0, 0.1, 0.0, 0.0]))) is None
    fast = se3_exp(np.array([0.0, 3.1, 0.0, 0.0, 0.0, 0.0]))
    assert loss.implausible(a, b, fast) == "the estimate moves 3.1 m/s (tracking_loss.max_speed_mps 3)"
    assert TrackingLoss(TrackingLossConfig(max_speed_mps=0.0)).implausible(a, b, fast) is None
    assert loss.implausible(b, b, fast) is None  # (same timestamp: no speed to judge)


def test_timestamp_jitter_does_not_make_a_normal_motion_fast() -> None:
    """Frames 1 s apart, then one only 0.1 s after its predecessor: its time counts as the median interval."""
    loss = TrackingLoss(TrackingLossConfig(max_speed_mps=3.0))
    step = se3_exp(np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    frames = [_frame(i, 5.0) for i in range(6)]
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        assert loss.implausible(a, b, step) is None
    squeezed = _frame(6, 5.0)
    squeezed.timestamp_s = frames[-1].timestamp_s + 0.1  # (2 m in 0.1 s would read 20 m/s)
    assert loss.implausible(frames[-1], squeezed, step) is None
    assert loss.implausible(frames[-1], squeezed, se3_exp(np.array([4.0, 0.0, 0.0, 0.0, 0.0, 0.0]))) is not None


def test_bridge_constant_velocity_and_identity() -> None:
    T_last = se3_exp(np.array([0.01, 0.0, 0.02, 0.0, 0.01, 0.0]))
    cfg = TrackingLossConfig(bridge="constant_velocity", sigma_trans_m=0.5, sigma_rot_deg=30.0)
    odo = TrackingLoss(cfg).bridge(_frame(7, 0.0), "dark", T_last)
    np.testing.assert_array_equal(odo.T_ref_cur, T_last)
    assert odo.T_ref_cur is not T_last  # a copy: the caller's motion stays its own
    np.testing.assert_allclose(np.diag(odo.cov_v_omega), [0.25] * 3 + [np.radians(30.0) ** 2] * 3)
    assert not odo.quality.ok and odo.quality.reason == "dark"
    still = TrackingLoss(TrackingLossConfig(bridge="identity")).bridge(_frame(7, 0.0), "dark", T_last)
    np.testing.assert_array_equal(still.T_ref_cur, np.eye(4))


def test_gaps_open_extend_and_close() -> None:
    loss = TrackingLoss(TrackingLossConfig())
    for i in (3, 4, 5):
        loss.bridge(_frame(i, 0.0), f"lost {i}", np.eye(4))
    assert loss.lost and loss.failures == 3
    assert loss.gaps == [{"first_frame": 3, "last_frame": 5, "reason": "lost 3"}]
    loss.recover(7)
    assert not loss.lost
    loss.bridge(_frame(9, 0.0), "again", np.eye(4))
    assert loss.failures == 4
    assert loss.gaps[1] == {"first_frame": 9, "last_frame": 9, "reason": "again"}


def test_gaps_report_uses_sequence_positions_and_timestamps() -> None:
    gaps = [{"first_frame": 1, "last_frame": 2, "reason": "dark"}]
    timestamps_s = [0.0, 0.5, 1.0, 1.5]
    frame_ids = [0, 3, 4, 6]  # frames 1 and 2 of the sequence were skipped
    (g,) = gaps_report(gaps, timestamps_s, frame_ids, "identity")
    assert g == {"first_frame": 3, "last_frame": 4, "n_frames": 2, "start_s": 0.5, "end_s": 1.0, "reason": "dark",
                 "bridge": "identity"}
    assert gaps_report([], timestamps_s, frame_ids, "identity") == []


@pytest.mark.parametrize("bad", [{"bridge": "teleport"}, {"sigma_trans_m": 0.0}])
def test_config_is_checked(bad: dict) -> None:
    with pytest.raises(ValueError):
        TrackingLossConfig(**bad)
