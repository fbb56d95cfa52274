"""What a run tells an observer (e.g. the Rerun viewer, `cemslam.slam.viewer`) while it tracks.

The pipeline and the tracker call these methods when an observer is given, and nothing else changes: without
one a run is exactly the same. An observer must return quickly (it is called on the tracking thread) and must
not modify what it is given.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from cemslam.backend.loop_closure import LoopClosure
    from cemslam.frontend.odometry import PreparedFrame
    from cemslam.geometry.trajectory import Trajectory
    from cemslam.io.tum import TumSequence


class RunObserver(Protocol):
    """Receives a run's frames, keyframes, loop closures and results as they come."""

    def on_start(self, seq: TumSequence, gt: Trajectory | None, frame_ids: Sequence[int]) -> None:
        """Before the first frame. ``frame_ids``: the sequence position of each tracker frame (it grows as the
        frames are read); ``gt``: the ground truth, if any."""

    def on_frame(self, frame: PreparedFrame, flow: Any, T_world_cam: np.ndarray) -> None:
        """After tracker frame ``frame.index`` was tracked.

        Args:
            frame: the frame at working resolution (with ``dynamic_mask`` set by the ``cemnet2`` front end).
            flow: (h, w, 2) pixels, flow from the previous frame, ``(flow, mask)`` from ``cemnet2``, or None.
            T_world_cam: (4, 4) the frame's online estimate.
        """

    def on_keyframe(self, i: int, T_world_cam: np.ndarray) -> None:
        """Tracker frame ``i`` became a keyframe; ``T_world_cam`` (4, 4) its online estimate."""

    def on_loop(self, closure: LoopClosure, T_world_cam_i: np.ndarray, T_world_cam_j: np.ndarray) -> None:
        """A loop closure between keyframes ``closure.i`` and ``closure.j`` entered the graph; (4, 4) online
        estimates of both."""

    def on_finish(self, raw: Trajectory, optimized: Trajectory, map_file: Path | None) -> None:
        """After the outputs (and the map, ``map_file``, if one was written) are in place."""

    def close(self) -> None:
        """Finish logging (also after a failed or interrupted run)."""
