"""Tests of `cemslam.backend.gtsam_convert`: Pose3 round trips, rigid checks, covariance floors, noise models."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from cemslam.backend.gtsam_convert import (
    floored_covariance,
    from_pose3,
    lm_params,
    noise_model,
    rigid_transform,
    to_pose3,
)
from cemslam.geometry.lie import cov_to_gtsam_order, se3_exp


def test_pose3_round_trip_is_exact() -> None:
    T = se3_exp(np.array([0.1, 0.2, -0.3, 0.4, 0.5, -0.6]))
    pose = to_pose3(T)
    assert np.array_equal(pose.translation(), T[:3, 3])
    back = from_pose3(pose)
    assert back.dtype == np.float64 and np.array_equal(back, T)


def test_rigid_transform_orthonormalises_and_copies() -> None:
    T = se3_exp(np.array([1.0, -2.0, 3.0, 0.3, 0.2, 0.1]))
    noisy = T.copy()
    noisy[:3, :3] += 1e-7 * np.arange(9).reshape(3, 3)  # within check_pose's 1e-5 tolerance
    out = rigid_transform("T", noisy)
    R = out[:3, :3]
    assert np.max(np.abs(R.T @ R - np.eye(3))) < 1e-14
    assert np.max(np.abs(R - T[:3, :3])) < 1e-5
    assert np.array_equal(out[:3, 3], T[:3, 3]) and np.array_equal(out[3], [0, 0, 0, 1])
    assert out is not noisy


@pytest.mark.parametrize(("T", "message"), [(np.eye(3), "shape"), (np.full((4, 4), np.nan), "non-finite"),
                                            (np.diag([1.0, 1.0, -1.0, 1.0]), "rotation")])
def test_rigid_transform_rejects(T: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=f"^T_i_j .*{message}"):
        rigid_transform("T_i_j", T)


def test_floored_covariance_clips_eigenvalues_only_below_the_floor() -> None:
    cov = np.diag([1e-12, 4.0, 9.0, 1e-2, 1e-4, 1.0])
    out = floored_covariance(cov, 1e-3, "cov")
    np.testing.assert_allclose(np.diag(out), [1e-6, 4.0, 9.0, 1e-2, 1e-4, 1.0], rtol=1e-12, atol=1e-18)
    assert np.array_equal(out, out.T)
    # A rotated covariance: the floor applies along its eigenvectors.
    Q = se3_exp(np.array([0, 0, 0, 0.3, -0.2, 0.5]))[:3, :3]
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = Q
    rotated = B @ cov @ B.T
    np.testing.assert_allclose(np.linalg.eigvalsh(floored_covariance(rotated, 1e-3, "cov")),
                               np.sort([1e-6, 4.0, 9.0, 1e-2, 1e-4, 1.0]), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize(
    ("cov", "message"),
    [(np.eye(5), "shape"), (np.diag([np.inf, 1, 1, 1, 1, 1.0]), "non-finite"),
     (np.eye(6) + 1e-3 * np.eye(6, k=1), "symmetric"), (-np.eye(6), "positive semi-definite")],
)
def test_floored_covariance_rejects(cov: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        floored_covariance(cov, 1e-5, "cov_v_omega")


def test_noise_model_reorders_to_gtsam_and_wraps_the_kernel() -> None:
    cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    plain = noise_model(cov, False, "huber", 1.345)
    assert not isinstance(plain, gtsam.noiseModel.Robust)
    np.testing.assert_allclose(plain.covariance(), cov_to_gtsam_order(cov), rtol=1e-12)
    assert not isinstance(noise_model(cov, True, "none", 1.345), gtsam.noiseModel.Robust)
    huber = noise_model(cov, True, "huber", 1.345)
    cauchy = noise_model(cov, True, "cauchy", 2.0)
    assert isinstance(huber, gtsam.noiseModel.Robust) and isinstance(huber.robust(), gtsam.noiseModel.mEstimator.Huber)
    assert isinstance(cauchy.robust(), gtsam.noiseModel.mEstimator.Cauchy)
    # Huber: quadratic inside k, so a 1-sigma error along the first GTSAM axis (omega_x, variance 4) costs 0.5.
    assert huber.loss(huber.mahalanobisDistance(np.array([2.0, 0, 0, 0, 0, 0]))) == pytest.approx(0.5)


def test_lm_params() -> None:
    p = lm_params(7, 1e-3, 1e-4)
    assert (p.getMaxIterations(), p.getRelativeErrorTol(), p.getAbsoluteErrorTol()) == (7, 1e-3, 1e-4)
