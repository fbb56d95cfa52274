"""Keyframes: when a new one starts, the keyframe-to-frame edge, and the keyframe's static depth."""

from __future__ import annotations

import numpy as np

from cemslam.config import KeyframeConfig
from cemslam.frontend.odometry import Odometry, PreparedFrame, TrackingQuality
from cemslam.slam.depth import static_depth
from cemslam.slam.edges import motion_size
from cemslam.slam.frontends import FrontEnd


def needs_new_keyframe(config: KeyframeConfig, T_kf_cur: np.ndarray, frames_since_kf: int, kf_inlier_ratio: float
                       ) -> bool:
    """Whether the current frame becomes a keyframe (`KeyframeConfig`; always when keyframes are disabled).

    Args:
        T_kf_cur: (4, 4) the current camera in the keyframe's camera.
        frames_since_kf: current frame index minus the keyframe's.
        kf_inlier_ratio: inlier ratio of tracking the current frame from the keyframe.
    """
    dist, ang = motion_size(T_kf_cur)
    return (not config.enabled or dist > config.max_translation_m or ang > config.max_rotation_deg
            or frames_since_kf >= config.max_frames or kf_inlier_ratio < config.min_inlier_ratio)


def track_from_keyframe(odometry: FrontEnd, config: KeyframeConfig, kf: PreparedFrame, cur: PreparedFrame,
                        T_kf_cur_guess: np.ndarray) -> Odometry:
    """The keyframe-to-frame estimate: refined from the chained guess (or tracked with flow, ``use_flow``).

    ``T_kf_cur_guess``: (4, 4) the chained frame-to-frame estimate. A singular system in the front end gives a
    failed estimate (``quality.ok`` False), not an exception.
    """
    try:
        if config.use_flow:
            return odometry.track(kf, cur, T_kf_cur_guess)
        return odometry.refine(kf, cur, T_kf_cur_guess)
    except np.linalg.LinAlgError as e:
        return Odometry(T_kf_cur_guess, np.eye(6), TrackingQuality(reason=f"front end: {e}"))


def static_keyframe(cur: PreparedFrame, odometry: FrontEnd) -> PreparedFrame:
    """``cur`` as a keyframe: its moving pixels (``cur.dynamic_mask``, if known) removed from its depth.

    Returns ``cur`` itself when it has no dynamic mask, else a frame prepared again at working resolution with the
    static depth, carrying ``cur``'s dynamic mask and its pull (moving objects take no part in keyframe tracking).
    """
    dyn = cur.dynamic_mask
    if dyn is None:
        return cur
    kf = odometry.prepare_working(cur.gray, static_depth(cur.depth_m, dyn), cur.intrinsics, cur.index,
                                  cur.timestamp_s, cur.rgb, cur.depth_timestamp_s)
    kf.dynamic_mask, kf.mover_pull = dyn, cur.mover_pull
    return kf
