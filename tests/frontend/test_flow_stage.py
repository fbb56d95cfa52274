"""The flow stage: sample points, flow samples, the flow residual and the robust rigid fit (`flow_irls`)."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.frontend.flow_stage import (
    FlowSamples,
    backproject,
    flow_irls,
    flow_residual,
    flow_samples,
    reference_points,
    sample_points,
)
from cemslam.frontend.frame_preparation import prepare_working_frame
from cemslam.frontend.frames import PreparedFrame
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.geometry.lie import se3_exp

K = np.array([100.0, 100.0, 39.5, 29.5])
TWIST = np.array([0.02, -0.01, 0.015, 0.01, -0.02, 0.005])  # [v, omega], metres and radians


def _frame(depth: np.ndarray) -> PreparedFrame:
    gray = np.zeros(depth.shape, np.uint8)
    return prepare_working_frame(gray, depth.astype(np.float32), K)


def _slanted_depth(h: int = 60, w: int = 80) -> np.ndarray:
    """A tilted plane 1.5-2.3 m away (not fronto-parallel, so the six degrees of freedom are observable)."""
    v, u = np.mgrid[0:h, 0:w]
    return (1.5 + 0.01 * u + 0.004 * v).astype(np.float32)


def _exact_targets(P: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy = K
    P1 = P @ T[:3, :3].T + T[:3, 3]
    return fx * P1[:, 0] / P1[:, 2] + cx, fy * P1[:, 1] / P1[:, 2] + cy


def test_irls_recovers_a_known_motion_from_exact_flow() -> None:
    cfg = OdometryConfig(depth_check=False, tol=1e-12, max_iterations=30)
    us, vs, Z = sample_points(cfg, _frame(_slanted_depth()))
    P = backproject(us, vs, Z, K)
    T_true = se3_exp(TWIST)
    u_obs, v_obs = _exact_targets(P, T_true)
    T, w, H, it, converged = flow_irls(cfg, P, u_obs, v_obs, np.zeros(us.size), np.eye(4), K)
    np.testing.assert_allclose(T, T_true, atol=1e-9)
    assert converged and 1 < it <= cfg.max_iterations
    assert w.shape == (us.size,) and np.all(w == 1.0)  # every residual below the robust scale
    assert H.shape == (6, 6) and np.all(np.linalg.eigvalsh(H) > 0)
    res, z1 = flow_residual(P, u_obs, v_obs, T, K)
    assert res.shape == (us.size, 2) and np.abs(res).max() < 1e-6
    assert np.all(z1 > 1.0)


def test_irls_with_one_iteration_is_the_first_order_step() -> None:
    """One linearised step leaves a second-order error that the iterations remove."""
    cfg = OdometryConfig(depth_check=False, tol=1e-12, max_iterations=30)
    us, vs, Z = sample_points(cfg, _frame(_slanted_depth()))
    P = backproject(us, vs, Z, K)
    T_true = se3_exp(TWIST)
    u_obs, v_obs = _exact_targets(P, T_true)
    one = OdometryConfig(depth_check=False, max_iterations=1)
    T1, *_, it1, converged1 = flow_irls(one, P, u_obs, v_obs, np.zeros(us.size), np.eye(4), K)
    assert it1 == 1 and not converged1
    assert np.abs(T1 - T_true).max() > 1e-5


def test_the_depth_check_zeroes_the_weights_of_disagreeing_depths() -> None:
    cfg = OdometryConfig(depth_check=True, tol=1e-12, max_iterations=30)
    us, vs, Z = sample_points(cfg, _frame(_slanted_depth()))
    P = backproject(us, vs, Z, K)
    u_obs, v_obs = _exact_targets(P, np.eye(4))
    Zcur = Z.copy()
    Zcur[::2] += 1.0  # every other target's current depth is a metre off
    _, w, *_ = flow_irls(cfg, P, u_obs, v_obs, Zcur, np.eye(4), K)
    assert np.all(w[::2] == 0.0) and np.all(w[1::2] == 1.0)


def test_sample_points_are_on_the_stride_grid_inside_the_border_and_the_depth_range() -> None:
    cfg = OdometryConfig(pixel_stride=4, border_px=6, depth_min_m=0.5, depth_max_m=2.0)
    depth = _slanted_depth()
    depth[:, :20] = 0.0  # no depth
    depth[:, 60:] = 3.0  # too far
    us, vs, Z = sample_points(cfg, _frame(depth))
    assert us.size > 0 and us.dtype.kind == "i" and Z.dtype == np.float64
    assert np.all((us - 6) % 4 == 0) and np.all((vs - 6) % 4 == 0)
    assert us.min() >= 20 and us.max() < 60 and vs.min() >= 6 and vs.max() < 60 - 6
    np.testing.assert_array_equal(Z, depth[vs, us])


def test_flow_samples_follow_the_flow_and_drop_targets_outside_the_border() -> None:
    cfg = OdometryConfig(pixel_stride=4, border_px=4)
    depth = _slanted_depth()
    ref, cur = _frame(depth), _frame(depth + 0.25)
    flow = np.zeros(depth.shape + (2,), np.float32)
    flow[..., 0] = 10.0  # everything 10 px to the right: the rightmost samples leave the image
    s = flow_samples(cfg, ref, cur, flow)
    all_us, _, _ = sample_points(cfg, ref)
    assert 0 < s.us.size < all_us.size
    np.testing.assert_array_equal(s.u_obs, s.us + 10.0)
    np.testing.assert_array_equal(s.v_obs, s.vs)
    assert s.u_obs.max() <= 80 - 1 - 4
    fx, fy, cx, cy = K
    np.testing.assert_allclose(s.P[:, 0], (s.us - cx) * s.P[:, 2] / fx)
    np.testing.assert_array_equal(s.P[:, 2], depth[s.vs, s.us])
    np.testing.assert_array_equal(s.Zcur, (depth + 0.25)[s.vs, s.us + 10])


def test_flow_samples_take_keeps_every_field_in_step() -> None:
    n = 5
    s = FlowSamples(np.arange(n), np.arange(n) + 10, np.arange(3 * n, dtype=float).reshape(n, 3),
                    np.arange(n) + 0.5, np.arange(n) + 1.5, np.arange(n) * 2.0)
    keep = np.array([True, False, True, True, False])
    t = s.take(keep)
    assert isinstance(t, FlowSamples)
    us, vs, P, u_obs, v_obs, Zcur = t  # (a tuple: unpacks in field order)
    np.testing.assert_array_equal(us, [0, 2, 3])
    np.testing.assert_array_equal(vs, [10, 12, 13])
    np.testing.assert_array_equal(P, s.P[keep])
    np.testing.assert_array_equal(u_obs, [0.5, 2.5, 3.5])
    np.testing.assert_array_equal(v_obs, [1.5, 3.5, 4.5])
    np.testing.assert_array_equal(Zcur, [0.0, 4.0, 6.0])


@pytest.mark.parametrize("covariance", ["measured", "inflated"])
def test_reference_points_are_kept_on_the_frame(covariance: str) -> None:
    cfg = OdometryConfig(covariance=covariance)
    ref = _frame(_slanted_depth())
    first = reference_points(cfg, ref)
    assert reference_points(cfg, ref) is first and len(ref.cache) == 1
    us, vs, P, neighbours = first
    assert P.shape == (us.size, 3)
    assert (neighbours is not None) == (covariance == "measured")
    other = reference_points(OdometryConfig(covariance=covariance, pixel_stride=cfg.pixel_stride * 2), ref)
    assert other[0].size < us.size and len(ref.cache) == 2
