"""Repeated frames (`TumSequence.repeated`: a colour or depth image sent again): their poses and report entry."""

from __future__ import annotations

from typing import Any

import numpy as np

from cemslam.geometry.trajectory import Trajectory


def with_repeated_frames(tracked: Trajectory, repeated: list[dict[str, Any]]) -> Trajectory:
    """``tracked`` plus a pose for each repeated frame (`TumSequence.repeated`), in time order.

    A repeated frame keeps its own timestamp and gets the tracked trajectory's pose at its ``pose_at_s`` (the
    capture time of its depth image; `Trajectory.interpolate`): a frame whose depth is re-sent gets exactly
    the pose of the frame that first had that depth, one whose colour alone is re-sent the pose interpolated
    at its own time.
    """
    if not repeated:
        return tracked
    stamps = np.array([float(r["timestamp_s"]) for r in repeated])
    T_world_cam = tracked.interpolate(np.array([float(r["pose_at_s"]) for r in repeated]))
    return Trajectory(np.concatenate([tracked.timestamps_s, stamps]),
                      np.concatenate([tracked.T_world_cam, T_world_cam])).sorted_by_time()


def repeated_report(repeated: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts and frame numbers of the repeated frames, for the report (not one record per frame)."""
    kinds = ("colour", "depth", "colour+depth")
    return {"n": len(repeated), **{k: sum(r["repeats"] == k for r in repeated) for k in kinds},
            "frames": [int(r["frame"]) for r in repeated]}
