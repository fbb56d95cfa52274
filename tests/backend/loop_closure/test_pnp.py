"""Tests of `cemslam.backend.loop_closure.pnp` on synthetic 3D-2D correspondences with a known pose."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.loop_closure import KeyframeRecord, LoopClosureConfig, verify_pair
from cemslam.backend.loop_closure.matching import forward_matches
from cemslam.backend.loop_closure.pnp import pnp_covariance, reproj_residuals
from cemslam.geometry.lie import se3_exp, se3_inv

K = np.array([300.0, 300.0, 160.0, 120.0])
T_CUR_OLD = se3_exp([0.1, -0.05, 0.08, 0.03, -0.05, 0.04])
N = 120


def _project(T_cam_old: np.ndarray, P: np.ndarray) -> np.ndarray:
    q = P @ T_cam_old[:3, :3].T + T_cam_old[:3, 3]
    return np.stack([K[0] * q[:, 0] / q[:, 2] + K[2], K[1] * q[:, 1] / q[:, 2] + K[3]], axis=1)


def _scene(seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    P = np.stack([rng.uniform(-1, 1, N), rng.uniform(-0.8, 0.8, N), rng.uniform(2, 4, N)], axis=1)
    desc = rng.integers(0, 256, (N, 32), dtype=np.uint8)
    return P, desc


def _pair(uv_cur: np.ndarray | None = None) -> tuple[KeyframeRecord, KeyframeRecord]:
    P, desc = _scene()
    old = KeyframeRecord(3, None, None, K, _project(np.eye(4), P), desc, points_cam=P.astype(np.float32))
    cur = KeyframeRecord(50, None, None, K, _project(T_CUR_OLD, P) if uv_cur is None else uv_cur, desc.copy())
    return old, cur


def _numeric_jacobian(T_cur_old: np.ndarray, P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """d residuals / d delta for T_old_cur_true = T_old_cur @ exp(delta), i.e. T_cur_old_true = exp(-delta) @ T_cur_old."""
    J = np.zeros((2 * len(P), 6))
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        rp, _ = reproj_residuals(se3_exp(-d) @ T_cur_old, P, uv, K)
        rm, _ = reproj_residuals(se3_exp(d) @ T_cur_old, P, uv, K)
        J[:, k] = ((rp - rm) / (2 * h)).ravel()
    return J


def test_reproj_residuals_known_values() -> None:
    P = np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0.0, 0.0, -1.0]])
    uv = np.array([[160.0, 120.0], [300.0, 50.0], [0.0, 0.0]])
    r, q = reproj_residuals(np.eye(4), P, uv, K)
    np.testing.assert_allclose(r[:2], [[0.0, 0.0], [310.0 - 300.0, 45.0 - 50.0]])
    assert np.all(r[2] == 1e6)  # behind the camera
    np.testing.assert_array_equal(q, P)


def test_pnp_covariance_matches_the_numeric_jacobian() -> None:
    P, _ = _scene()
    uv = _project(T_CUR_OLD, P)
    r, q = reproj_residuals(T_CUR_OLD, P, uv, K)
    J = _numeric_jacobian(T_CUR_OLD, P, uv)
    cov = pnp_covariance(q, K, r, 0.5)  # exact residuals: the floor 0.5 px sets the scale
    np.testing.assert_allclose(cov, 0.25 * np.linalg.inv(J.T @ J), rtol=1e-4, atol=1e-12)
    noisy = r + np.random.default_rng(2).normal(0, 2.0, r.shape)
    s2 = float(np.sum(noisy**2)) / (2 * N - 6)
    np.testing.assert_allclose(pnp_covariance(q, K, noisy, 0.5), s2 * np.linalg.inv(J.T @ J), rtol=1e-4, atol=1e-12)


def test_verify_pair_recovers_the_pose_and_its_covariance() -> None:
    old, cur = _pair()
    cfg = LoopClosureConfig()
    lc, reason = verify_pair(old, cur, cfg)
    assert lc is not None and reason == "ok"
    assert (lc.i, lc.j, lc.n_inliers, lc.inlier_ratio, lc.appearance_score) == (3, 50, N, 1.0, 1.0)
    np.testing.assert_allclose(lc.T_i_j, se3_inv(T_CUR_OLD), atol=1e-5)
    assert lc.rms_reproj_px < 1e-3
    P = old.points_cam.astype(np.float64)
    J = _numeric_jacobian(se3_inv(lc.T_i_j), P, cur.keypoints_uv)
    expected = cfg.cov_inflation * cfg.min_reproj_sigma_px**2 * np.linalg.inv(J.T @ J)
    np.testing.assert_allclose(lc.cov_v_omega, expected, rtol=1e-3, atol=1e-12)
    fixed, _ = verify_pair(old, cur, LoopClosureConfig(covariance="fixed"))
    np.testing.assert_allclose(fixed.cov_v_omega, np.diag([0.02**2] * 3 + [0.01**2] * 3))


def test_verify_pair_rejects_outliers_and_counts_them() -> None:
    old, cur = _pair()
    uv = cur.keypoints_uv.copy()
    uv[:30] = uv[:30][::-1] + 40.0  # 30 wrong correspondences, far beyond the 3 px threshold
    shuffled = KeyframeRecord(50, None, None, K, uv, cur.descriptors)
    lc, reason = verify_pair(old, shuffled, LoopClosureConfig())
    assert lc is not None, reason
    assert lc.n_inliers == N - 30 and lc.inlier_ratio == pytest.approx((N - 30) / N)
    np.testing.assert_allclose(lc.T_i_j, se3_inv(T_CUR_OLD), atol=1e-5)
    lc, reason = verify_pair(old, shuffled, LoopClosureConfig(min_inlier_ratio=0.8))
    assert lc is None and reason.startswith("inlier ratio too low")


def test_verify_pair_reasons_and_errors() -> None:
    old, cur = _pair()
    other = np.random.default_rng(9).integers(0, 256, (N, 32), dtype=np.uint8)
    lc, reason = verify_pair(old, KeyframeRecord(50, None, None, K, cur.keypoints_uv, other))
    assert lc is None and reason.startswith("too few mutual matches")
    no_depth = KeyframeRecord(3, None, None, K, old.keypoints_uv, old.descriptors,
                              points_cam=np.full((N, 3), np.nan, np.float32))  # fmt: skip
    lc, reason = verify_pair(no_depth, cur)
    assert lc is None and reason.startswith("too few matches with valid depth")
    with pytest.raises(ValueError, match="neither images nor keypoint points"):
        verify_pair(KeyframeRecord(3, None, None, K, old.keypoints_uv, old.descriptors), cur)
    with pytest.raises(ValueError, match="same index"):
        verify_pair(old, KeyframeRecord(3, None, None, K, cur.keypoints_uv, cur.descriptors))
    with pytest.raises(ValueError, match="descriptors"):
        verify_pair(old, KeyframeRecord(50, None, None, K, cur.keypoints_uv, cur.descriptors[:, :16]))


def test_verify_pair_uses_the_given_forward_matches() -> None:
    """The appearance gate's matches, passed on, give the same closure; other matches give another outcome."""
    old, cur = _pair()
    cfg = LoopClosureConfig()
    fresh, _ = verify_pair(old, cur, cfg)
    reused, _ = verify_pair(old, cur, cfg, forward_matches(old, cur, cfg.ratio_test))
    assert fresh is not None and reused is not None
    np.testing.assert_array_equal(reused.T_i_j, fresh.T_i_j)
    np.testing.assert_array_equal(reused.cov_v_omega, fresh.cov_v_omega)
    assert reused.n_inliers == fresh.n_inliers and reused.appearance_score == fresh.appearance_score
    # The matches given are the ones used: too few of them and the pair is rejected.
    lc, reason = verify_pair(old, cur, cfg, {k: k for k in range(10)})
    assert lc is None and "too few mutual matches: 10" in reason
