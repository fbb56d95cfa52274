"""Dense verification of feature-based (PnP) loop closures with the front end, started from their pose."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np

from cemslam.backend.loop_closure import LoopClosure, LoopClosureDetector
from cemslam.config import LoopRefinementConfig
from cemslam.frontend.flow_classical import ClassicalFlow
from cemslam.frontend.odometry import PreparedFrame
from cemslam.geometry.lie import se3_inv
from cemslam.slam.edges import fail_if_not_finite, motion_size
from cemslam.slam.frontends import FrontEnd

log = logging.getLogger(__name__)

FrameLoader = Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Re-reads tracker frame ``k``: ``(rgb (H, W, 3) uint8, depth_m (H, W) float32 metres, intrinsics (4,))`` at
full resolution (for dense loop verification of keyframes whose images the loop detector dropped)."""


class LoopVerifier:
    """Re-estimates a PnP loop closure with the front end; keeps it only where both agree (`LoopRefinementConfig`)."""

    def __init__(self, config: LoopRefinementConfig, odometry: FrontEnd, frame_loader: FrameLoader | None = None
                 ) -> None:
        self.config = config
        self.odometry = odometry
        self.frame_loader = frame_loader
        self._flow: ClassicalFlow | None = None  # made on the first verification

    def verify(self, closure: LoopClosure, cur: PreparedFrame, detector: LoopClosureDetector | None
               ) -> LoopClosure | None:
        """Dense verification of ``closure`` (older keyframe ``closure.i``, stored in ``detector``) to ``cur``.

        Returns the closure with the front end's pose and covariance, or None when the dense estimate fails
        or disagrees with the PnP pose by more than ``loop_refinement.max_disagreement_m`` / ``_deg``.
        """
        cfg = self.config
        if not cfg.enabled or detector is None:
            return closure
        rec = detector.keyframes[closure.i]
        if rec.gray is not None and rec.depth_m is not None:
            old = self.odometry.prepare_working(rec.gray, rec.depth_m, rec.intrinsics, closure.i)
        elif self.frame_loader is not None:  # its images were dropped (loops.keep_images): read it again
            old = self.odometry.prepare(*self.frame_loader(closure.i), closure.i)
        else:
            log.debug("loop %d-%d not verified densely: the keyframe's images are gone", closure.i, closure.j)
            return None
        if self.odometry.uses_flow:
            # Loop verification always uses the classical flow: stored keyframes keep grey and depth only.
            if self._flow is None:
                self._flow = ClassicalFlow(cfg.flow)
            res = self.odometry.track_with_flow(old, cur, self._flow(old.gray, cur.gray), closure.T_i_j)
        else:
            res = self.odometry.track(old, cur, closure.T_i_j)
        fail_if_not_finite(res)
        if not res.quality.ok or res.quality.inlier_ratio < cfg.min_inlier_ratio:
            log.debug("loop %d-%d rejected by dense verification: %s (inliers %.2f)", closure.i, closure.j,
                      res.quality.reason or "low inlier ratio", res.quality.inlier_ratio)
            return None
        dist, ang = motion_size(se3_inv(closure.T_i_j) @ res.T_ref_cur)
        if dist > cfg.max_disagreement_m or ang > cfg.max_disagreement_deg:
            log.debug("loop %d-%d rejected: dense and PnP poses differ by %.3f m, %.2f deg", closure.i, closure.j,
                      dist, ang)
            return None
        log.info("loop closure %d <-> %d accepted (PnP %d inliers; dense inliers %.2f, moved %.3f m %.2f deg)",
                 closure.i, closure.j, closure.n_inliers, res.quality.inlier_ratio, dist, ang)
        return dataclasses.replace(closure, T_i_j=res.T_ref_cur, cov_v_omega=res.cov_v_omega * cfg.cov_scale)

    def release(self) -> None:
        """Free the verification flow (it is made again if needed)."""
        self._flow = None
