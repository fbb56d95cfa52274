"""Keyframe policy and keyframe depth (the frame itself, its moving pixels removed)."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.config import KeyframeConfig
from cemslam.frontend.frames import MoverPull
from cemslam.frontend.odometry import PreparedFrame
from cemslam.geometry.lie import se3_exp
from cemslam.slam.keyframes import needs_new_keyframe, static_keyframe

CFG = KeyframeConfig(max_translation_m=0.08, max_rotation_deg=6.0, max_frames=12, min_inlier_ratio=0.5)


def _T(trans_m: float = 0.0, rot_deg: float = 0.0) -> np.ndarray:
    return se3_exp(np.array([trans_m, 0.0, 0.0, 0.0, np.radians(rot_deg), 0.0]))


@pytest.mark.parametrize(("T", "frames", "inliers", "new"), [
    (_T(0.05, 3.0), 5, 0.9, False),  # close, recent, well tracked
    (_T(0.09), 5, 0.9, True),  # moved too far
    (_T(0.0, 7.0), 5, 0.9, True),  # turned too much
    (_T(), 12, 0.9, True),  # too many frames
    (_T(), 11, 0.9, False),
    (_T(), 3, 0.4, True),  # tracked from the keyframe with too few inliers
])
def test_needs_new_keyframe(T: np.ndarray, frames: int, inliers: float, new: bool) -> None:
    assert needs_new_keyframe(CFG, T, frames, inliers) is new


def test_every_frame_is_a_keyframe_when_disabled() -> None:
    off = KeyframeConfig(enabled=False)
    assert needs_new_keyframe(off, np.eye(4), 1, 1.0)


class _Prepare:
    """Stands in for the front end's ``prepare_working``: records the depth it is given."""

    def prepare_working(self, gray, depth_m, intrinsics, index, timestamp_s=0.0, rgb=None,  # noqa: ANN001, ANN201
                        depth_timestamp_s=None):  # noqa: ANN001
        return PreparedFrame(gray, depth_m, intrinsics, index, timestamp_s, rgb, depth_timestamp_s=depth_timestamp_s)


def _frame(mask: np.ndarray | None = None) -> PreparedFrame:
    f = PreparedFrame(np.zeros((4, 5), np.uint8), np.full((4, 5), 2.0, np.float32), np.array([5.0, 5, 2.5, 2]),
                      index=7, timestamp_s=1.0, depth_timestamp_s=1.01)
    f.dynamic_mask = mask
    return f


def test_static_keyframe() -> None:
    cur = _frame()
    assert static_keyframe(cur, _Prepare()) is cur  # no mask: the frame itself
    mask = np.zeros((4, 5), bool)
    mask[1, 2] = True
    masked = _frame(mask)
    masked.mover_pull = MoverPull(np.ones(6), np.eye(6))
    kf = static_keyframe(masked, _Prepare())
    expected = np.full((4, 5), 2.0, np.float32)
    expected[1, 2] = 0.0  # moving pixels take no part in keyframe tracking
    np.testing.assert_array_equal(kf.depth_m, expected)
    assert kf is not masked and kf.dynamic_mask is mask and kf.index == 7 and kf.depth_timestamp_s == 1.01
    assert kf.mover_pull is masked.mover_pull  # (the mask's pull goes on with it)
    np.testing.assert_array_equal(masked.depth_m, 2.0)  # the frame's own depth is left alone
