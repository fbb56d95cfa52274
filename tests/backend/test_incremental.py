"""Tests of `cemslam.backend.incremental`: ISAM2 fed in batches, queries, release."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from cemslam.backend.gtsam_convert import to_pose3
from cemslam.backend.incremental import IncrementalSolver
from cemslam.geometry.lie import se3_exp

NOISE = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)


def _chain(n: int) -> list[np.ndarray]:
    step = se3_exp([0.1, 0.0, 0.02, 0.0, 0.05, 0.01])
    poses = [se3_exp([1.0, -1.0, 0.5, 0.1, 0.0, 0.2])]
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return poses


def test_batches_give_the_exact_chain() -> None:
    truth = _chain(5)
    inc = IncrementalSolver()
    assert inc.estimate() is None and inc.poses([0]) == {} and inc.pose(0) is None
    inc.add_value(0, to_pose3(truth[0]))
    inc.add_factor(gtsam.PriorFactorPose3(X(0), to_pose3(truth[0]), NOISE))
    assert inc.update() == 1
    for k in range(1, 5):
        inc.add_value(k, to_pose3(truth[k] @ se3_exp([0.01, 0, 0, 0, 0.01, 0])))  # a perturbed start
        inc.add_factor(gtsam.BetweenFactorPose3(X(k - 1), X(k), to_pose3(np.linalg.inv(truth[k - 1]) @ truth[k]), NOISE))
        assert inc.update() == 1
    assert inc.update() == 0  # nothing queued
    got = inc.poses([0, 2, 4, 99])
    assert sorted(got) == [0, 2, 4]
    for k, T in got.items():
        np.testing.assert_allclose(T, truth[k], atol=1e-6)
        np.testing.assert_allclose(inc.pose(k), T, atol=1e-12)
    assert inc.pose(99) is None
    assert inc.estimate().size() == 5


def test_release_frees_and_refuses() -> None:
    inc = IncrementalSolver()
    inc.add_value(0, to_pose3(np.eye(4)))
    inc.add_factor(gtsam.PriorFactorPose3(X(0), to_pose3(np.eye(4)), NOISE))
    inc.update()
    inc.release()
    assert inc.released and inc.estimate() is None and inc.poses([0]) == {} and inc.pose(0) is None
    inc.add_value(1, to_pose3(np.eye(4)))  # ignored once released
    with pytest.raises(RuntimeError, match="released"):
        inc.update()
