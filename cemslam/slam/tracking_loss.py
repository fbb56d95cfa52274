"""Tracking loss: which pairs cannot be tracked, the weak factor that bridges a lost frame, and the gaps.

A lost frame gets its pose from a weak bridging factor (`TrackingLossConfig`); consecutive lost frames form
one gap (``{"first_frame", "last_frame", "reason"}``, tracker frame indices). The first good pair after a gap
ends it; the tracker then re-anchors (the pair's reference frame becomes a keyframe).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from cemslam.config import TrackingLossConfig
from cemslam.frontend.odometry import Odometry, PreparedFrame, TrackingQuality

log = logging.getLogger(__name__)


class TrackingLoss:
    """Decides when a pair is lost, makes the bridging measurement and keeps the tracking gaps."""

    def __init__(self, config: TrackingLossConfig) -> None:
        self.config = config
        self.failures = 0
        """Lost frames so far (each bridged)."""
        self.gaps: list[dict[str, Any]] = []
        """Tracking gaps: ``{"first_frame", "last_frame", "reason"}`` (frame indices of the tracker, whose
        poses came from the bridging factor)."""
        self.lost = False
        """The last frame was lost (a gap is open)."""
        self._intervals: deque[float] = deque(maxlen=31)  # the last frame intervals, s (for `implausible`)

    def untrackable(self, ref: PreparedFrame, cur: PreparedFrame) -> str | None:
        """Why the pair cannot be tracked before trying (a uniform, e.g. all-black, image), else None."""
        min_std = self.config.min_image_std
        for name, f in (("reference", ref), ("current", cur)):
            std = f.cache.get(("grey_std",))  # (each frame is tested twice: as current, then as reference)
            if std is None:
                std = f.cache[("grey_std",)] = float(cv2.meanStdDev(f.gray)[1][0, 0])  # (np.std's value, ~20x faster)
            if not std >= min_std:
                return f"{name} image {f.index} is uniform (grey std {std:.2f} < {min_std})"
        return None

    def implausible(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur: np.ndarray) -> str | None:
        """Why the estimate ``T_ref_cur`` (4, 4) of the pair is not believable (faster than
        ``tracking_loss.max_speed_mps``), else None.

        The time between the frames is at least the median of the last pairs' (timestamp jitter that squeezes two
        frames together does not make a normal motion read as a fast one)."""
        v_max = self.config.max_speed_mps
        dt = cur.timestamp_s - ref.timestamp_s
        if v_max <= 0 or not dt > 0:
            return None
        self._intervals.append(dt)
        dt = max(dt, float(np.median(self._intervals)))
        speed = float(np.linalg.norm(T_ref_cur[:3, 3])) / dt
        if speed > v_max:
            return f"the estimate moves {speed:.1f} m/s (tracking_loss.max_speed_mps {v_max:g})"
        return None

    def bridge(self, cur: PreparedFrame, reason: str, T_ref_cur_last: np.ndarray) -> Odometry:
        """Record that frame ``cur`` is lost (open or extend a gap); return the weak measurement bridging it.

        Args:
            cur: the lost frame.
            reason: why it is lost (logged, kept in the gap).
            T_ref_cur_last: (4, 4) the last good frame-to-frame motion (for ``bridge = "constant_velocity"``).

        Returns:
            The motion from the previous frame to ``cur`` (`Odometry.T_ref_cur`) with the covariance of
            ``tracking_loss.sigma_trans_m`` / ``sigma_rot_deg``.
        """
        i = cur.index
        tl = self.config
        self.failures += 1
        T_prev_cur = T_ref_cur_last.copy() if tl.bridge == "constant_velocity" else np.eye(4)
        sig = np.array([tl.sigma_trans_m] * 3 + [np.radians(tl.sigma_rot_deg)] * 3)
        odo = Odometry(T_prev_cur, np.diag(sig**2), TrackingQuality(reason=reason))
        if self.lost:
            self.gaps[-1]["last_frame"] = i
            log.info("frame %d: still lost (%s)", i, reason)
        else:
            self.gaps.append({"first_frame": i, "last_frame": i, "reason": reason})
            log.warning("frame %d (t=%.3f s): tracking lost (%s); bridging with a weak %s factor until tracking "
                        "recovers", i, cur.timestamp_s, reason, tl.bridge.replace("_", " "))
        self.lost = True
        return odo

    def recover(self, i: int) -> None:
        """The pair ``(i - 1, i)`` was tracked after a gap: close it (frame ``i - 1`` becomes the new anchor)."""
        gap = self.gaps[-1]
        log.warning("frame %d: tracking recovered after a gap of %d frames (%d-%d); re-anchored at frame %d",
                    i, gap["last_frame"] - gap["first_frame"] + 1, gap["first_frame"], gap["last_frame"], i - 1)
        self.lost = False


def gaps_report(gaps: list[dict[str, Any]], timestamps_s: Sequence[float], frame_ids: Sequence[int],
                bridge: str) -> list[dict[str, Any]]:
    """Tracking gaps with sequence positions (``frame``) and timestamps (s), for the report.

    ``timestamps_s`` and ``frame_ids`` are indexed by tracker frame; ``bridge`` is ``tracking_loss.bridge``.
    """
    return [{"first_frame": frame_ids[g["first_frame"]], "last_frame": frame_ids[g["last_frame"]],
             "n_frames": g["last_frame"] - g["first_frame"] + 1, "start_s": timestamps_s[g["first_frame"]],
             "end_s": timestamps_s[g["last_frame"]], "reason": g["reason"], "bridge": bridge}
            for g in gaps]
