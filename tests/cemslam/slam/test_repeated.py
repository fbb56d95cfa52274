"""Repeated frames get the tracked pose at their depth's capture time, in time order."""

from __future__ import annotations

import numpy as np

from cemslam.geometry.trajectory import Trajectory
from cemslam.slam.repeated import repeated_report, with_repeated_frames


def _tracked() -> Trajectory:
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [0.0, 1.0, 2.0]
    return Trajectory(np.array([0.0, 1.0, 2.0]), T)


REPEATED = [
    {"frame": 1, "timestamp_s": 0.5, "pose_at_s": 0.0, "repeats": "depth"},  # depth of frame 0 re-sent
    {"frame": 4, "timestamp_s": 1.5, "pose_at_s": 1.5, "repeats": "colour"},  # colour re-sent: own time
]


def test_with_repeated_frames() -> None:
    out = with_repeated_frames(_tracked(), REPEATED)
    np.testing.assert_allclose(out.timestamps_s, [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(out.T_world_cam[:, 0, 3], [0.0, 0.0, 1.0, 1.5, 2.0])


def test_nothing_repeated_is_the_same_trajectory() -> None:
    tracked = _tracked()
    assert with_repeated_frames(tracked, []) is tracked


def test_repeated_report() -> None:
    assert repeated_report(REPEATED) == {"n": 2, "colour": 1, "depth": 1, "colour+depth": 0, "frames": [1, 4]}
    assert repeated_report([]) == {"n": 0, "colour": 0, "depth": 0, "colour+depth": 0, "frames": []}
