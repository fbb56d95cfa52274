"""Open3D peers as front ends: frame convention, covariance order and frame, interface of the Tracker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cemslam.frontend.odometry import OdometryConfig
from cemslam.frontend.odometry_open3d import (
    Open3dFrame,
    Open3dOdometry,
    Open3dOdometryConfig,
    covariance_from_open3d_information,
)
from cemslam.geometry.lie import adjoint, rotation_angle_deg, se3_exp, se3_inv
from cemslam.geometry.trajectory import read_tum
from cemslam.io.tum import TumSequence


@pytest.fixture(scope="module")
def sample(sample_dir: Path) -> tuple[TumSequence, np.ndarray]:
    return TumSequence(sample_dir), read_tum(sample_dir / "groundtruth.txt").T_world_cam


def _frames(odo: Open3dOdometry, seq: TumSequence, idx: tuple[int, ...]) -> list[Open3dFrame]:
    return [odo.prepare(seq.frame(i).rgb, seq.frame(i).depth_m, seq.intrinsics.as_array(), i) for i in idx]


@pytest.mark.parametrize("method", ["open3d_legacy", "open3d_tensor"])
def test_recovers_known_motion_as_T_ref_cur(sample: tuple[TumSequence, np.ndarray], method: str) -> None:
    """Synthetic frames with exact ground truth: the estimate is T_ref_cur (not its inverse)."""
    seq, gt = sample
    odo = Open3dOdometry(OdometryConfig(method=method))
    ref, cur = _frames(odo, seq, (10, 11))
    res = odo.track(ref, cur)
    T_true = se3_inv(gt[10]) @ gt[11]
    E = se3_inv(T_true) @ res.T_ref_cur
    assert res.quality.ok, res.quality.reason
    assert np.linalg.norm(E[:3, 3]) < 0.3 * np.linalg.norm(T_true[:3, 3])
    assert rotation_angle_deg(E[:3, :3]) < 0.3 * rotation_angle_deg(T_true[:3, :3])
    # The inverse would be far off: the motion is large against the error.
    E_inv = se3_inv(T_true) @ se3_inv(res.T_ref_cur)
    assert np.linalg.norm(E_inv[:3, 3]) > 3 * np.linalg.norm(E[:3, 3])
    # The Tracker's interface: flow is ignored, refine tracks from the guess.
    assert np.allclose(odo.track_with_flow(ref, cur, None, np.eye(4)).T_ref_cur, res.T_ref_cur, atol=1e-5)  # parallel sums
    assert odo.refine(ref, cur, res.T_ref_cur).quality.ok


@pytest.mark.parametrize("method", ["open3d_legacy", "open3d_tensor"])
def test_covariance_translation_block_is_the_point_to_point_one(sample: tuple[TumSequence, np.ndarray],
                                                                method: str) -> None:
    """Open3D's information is [omega, v]: its translation block is N * I (point-to-point correspondences).

    After our conversion the *first* 3x3 block of the information (inverse covariance) is that isotropic
    one and the rotation block is not, which fails if the order is left unswapped.
    """
    seq, _ = sample
    cfg = Open3dOdometryConfig(cov_scale=1.0)
    odo = Open3dOdometry(OdometryConfig(method=method), cfg)
    ref, cur = _frames(odo, seq, (20, 21))
    res = odo.track(ref, cur)
    assert res.quality.ok
    info = np.linalg.inv(res.cov_v_omega)
    A = adjoint(res.T_ref_cur)  # undo the (small) move to the right perturbation: info_left = A^-T info A^-1
    Ai = np.linalg.inv(A)
    info_left = Ai.T @ info @ Ai
    tt = info_left[:3, :3]
    assert np.allclose(tt, np.eye(3) * tt[0, 0], rtol=1e-6, atol=1e-6 * tt[0, 0])
    rr = np.diag(info_left[3:, 3:])
    assert rr.max() / rr.min() > 1.5  # rotation about the optical axis is constrained differently
    assert tt[0, 0] == pytest.approx(res.quality.n_points, rel=0.01)


def test_covariance_moves_to_the_right_perturbation() -> None:
    """exp(xi) T = T exp(Ad(T^-1) xi): a left-perturbation covariance maps through the adjoint."""
    rng = np.random.default_rng(0)
    T = se3_exp(np.array([0.3, -0.2, 0.5, 0.2, -0.4, 0.3]))
    L = rng.normal(size=(6, 6))
    cov_left = L @ L.T + np.eye(6)  # [v, omega]
    perm = np.array([3, 4, 5, 0, 1, 2])
    info_o3d = np.linalg.inv(cov_left)[np.ix_(perm, perm)]  # Open3D's [omega, v] order
    cov = covariance_from_open3d_information(info_o3d, T, 2.0)
    # Sample check of the identity exp(xi) T = T exp(delta) with delta = Ad(T^-1) xi.
    xi = np.linalg.cholesky(cov_left) @ rng.normal(size=6) * 1e-4
    delta = adjoint(se3_inv(T)) @ xi
    assert np.allclose(se3_exp(xi) @ T, T @ se3_exp(delta), atol=1e-10)
    A = adjoint(se3_inv(T))
    assert np.allclose(cov, 2.0 * A @ cov_left @ A.T, rtol=1e-9)
    with pytest.raises(ValueError):
        covariance_from_open3d_information(np.zeros((5, 5)), T, 1.0)


def test_failure_on_blank_frames(sample: tuple[TumSequence, np.ndarray]) -> None:
    seq, _ = sample
    odo = Open3dOdometry(OdometryConfig(method="open3d_tensor"))
    f = seq.frame(0)
    blank = odo.prepare(f.rgb, np.zeros_like(f.depth_m), seq.intrinsics.as_array(), 1)
    ref = odo.prepare(f.rgb, f.depth_m, seq.intrinsics.as_array(), 0)
    res = odo.track(ref, blank, np.eye(4))
    assert not res.quality.ok and res.quality.reason
    assert np.allclose(np.diag(res.cov_v_omega)[:3], 1.0)  # the large failure covariance
    with pytest.raises(ValueError):
        Open3dOdometry(OdometryConfig(method="classical"))
