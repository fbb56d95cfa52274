"""Keyframes: when a new one starts, the keyframe-to-frame edge, and the keyframe's depth fused from its
predecessors (``depth_fusion.enabled``)."""

from __future__ import annotations

import collections

import numpy as np

from cemslam.backend.depth_fusion import DepthFusionConfig, KeyframeDepthFuser
from cemslam.config import KeyframeConfig
from cemslam.frontend.odometry import Odometry, PreparedFrame, TrackingQuality
from cemslam.geometry.lie import se3_inv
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


class KeyframeDepth:
    """The static depth of the recent frames and their online poses, fused into the next keyframe's depth.

    Without ``depth_fusion.enabled`` a keyframe keeps its own depth (its moving pixels, if known, removed).
    """

    def __init__(self, config: DepthFusionConfig) -> None:
        self.config = config
        self._recent: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque(
            maxlen=max(1, config.max_neighbours))  # (depth_m, T_world_cam estimate) of past frames

    def __len__(self) -> int:
        return len(self._recent)

    def add(self, depth_m: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Keep a past frame's static depth ``depth_m`` ((h, w) metres) and its (4, 4) pose estimate."""
        self._recent.append((depth_m, T_world_cam))

    def clear(self) -> None:
        """Forget the past frames (a tracking gap: nothing is fused across it; or the end of tracking)."""
        self._recent.clear()

    def keyframe(self, cur: PreparedFrame, T_world_kf: np.ndarray, odometry: FrontEnd) -> PreparedFrame:
        """``cur`` as a keyframe: its depth fused from the kept frames (``T_world_kf`` (4, 4) its pose estimate).

        Returns ``cur`` itself when there is nothing to change, else a frame prepared again at working resolution
        with the fused (or static) depth, carrying ``cur``'s dynamic mask.
        """
        dyn = cur.dynamic_mask
        if not self.config.enabled or not self._recent:
            if dyn is None:
                return cur
            fused = static_depth(cur.depth_m, dyn)  # moving objects take no part in keyframe tracking
        else:
            fuser = KeyframeDepthFuser(cur.depth_m, cur.intrinsics, self.config, mask=dyn)
            for depth, T_world_nb in reversed(self._recent):
                fuser.add(depth, se3_inv(T_world_kf) @ T_world_nb)
            fused, _ = fuser.fused()
        kf = odometry.prepare_working(cur.gray, fused, cur.intrinsics, cur.index, cur.timestamp_s, cur.rgb)
        kf.dynamic_mask = dyn
        return kf
