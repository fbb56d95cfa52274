"""Motion-field layers: known twists are recovered, gradients are right, the sign convention holds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cemslam.frontend import motion_field as mf
from cemslam.geometry.lie import se3_exp, se3_inv

K = torch.tensor([[520.0, 515.0, 161.3, 118.7]], dtype=torch.float64)


def _depth(h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 0.8 + 2.5 * torch.rand(1, 1, h, w, generator=g, dtype=torch.float64)


def _project(P: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    fx, fy, cx, cy = k[0]
    return torch.stack([fx * P[..., 0] / P[..., 2] + cx, fy * P[..., 1] / P[..., 2] + cy], dim=-1)


def test_known_twist_is_recovered_exactly_float64() -> None:
    h, w = 24, 32
    depth = _depth(h, w)
    twist = torch.tensor([[0.012, -0.007, 0.02, 0.003, -0.011, 0.006]], dtype=torch.float64)
    flow = mf.motion_field(1.0 / depth, twist, K)
    assert flow.shape == (1, 2, h, w)
    est = mf.fit_twist(1.0 / depth, flow, torch.ones(1, 1, h, w, dtype=torch.float64), K)
    assert torch.allclose(est, twist, atol=1e-9, rtol=0)


def test_batched_and_float32() -> None:
    h, w = 60, 80  # a full (small) image with its principal point at the centre
    depth = torch.cat([_depth(h, w, 1), _depth(h, w, 2)]).float()
    twist = torch.tensor([[0.01, 0.0, -0.02, 0.0, 0.004, 0.0], [0.0, 0.015, 0.0, -0.003, 0.0, 0.008]])
    k = torch.tensor([[70.0, 68.0, 40.2, 29.6]]).expand(2, 4)
    flow = mf.motion_field(1.0 / depth, twist, k)
    est = mf.fit_twist(1.0 / depth, flow, torch.ones(2, 1, h, w), k)
    assert est.dtype == torch.float32
    assert torch.allclose(est, twist, atol=1e-5)


def test_weights_select_pixels() -> None:
    """Corrupted pixels with weight zero do not affect the fit."""
    h, w = 20, 20
    depth = _depth(h, w)
    twist = torch.tensor([[0.01, 0.02, 0.0, 0.001, 0.002, -0.003]], dtype=torch.float64)
    flow = mf.motion_field(1.0 / depth, twist, K)
    weights = torch.ones(1, 1, h, w, dtype=torch.float64)
    flow[..., :5, :] += 7.0
    weights[..., :5, :] = 0.0
    est = mf.fit_twist(1.0 / depth, flow, weights, K)
    assert torch.allclose(est, twist, atol=1e-9)


def test_sign_convention_against_exact_rigid_motion() -> None:
    """The fitted twist is the scene motion T_cur_prev = exp([tau, omega]); camera motion is its inverse."""
    h, w = 30, 40
    depth = _depth(h, w, 3)
    xi = np.array([0.004, -0.003, 0.006, 0.002, -0.0015, 0.001])  # [v, omega] of T_cur_prev
    T_cur_prev = torch.from_numpy(se3_exp(xi))
    x, y = mf.pixel_grid(h, w, K)
    fx, fy, cx, cy = K[0]
    Z = depth.reshape(1, -1)
    P = torch.stack([x * Z / fx, y * Z / fy, Z], dim=-1)[0]
    P1 = P @ T_cur_prev[:3, :3].T + T_cur_prev[:3, 3]
    uv0 = torch.stack([x[0] + cx, y[0] + cy], dim=-1)
    flow = (_project(P1, K) - uv0).T.reshape(1, 2, h, w)
    est = mf.fit_twist(1.0 / depth, flow, torch.ones(1, 1, h, w, dtype=torch.float64), K)[0].numpy()
    # First-order model: agreement up to second-order terms.
    assert np.allclose(est, xi, atol=5e-5)
    # The camera's motion is the inverse: its translation is about -tau.
    T_prev_cur = se3_inv(se3_exp(est))
    assert np.allclose(T_prev_cur[:3, 3], -xi[:3], atol=1e-4)


def test_Q_is_the_jacobian_of_projection_under_left_perturbation() -> None:
    """d/d(delta) project(exp(delta) P) at delta=0 equals Q at P's pixel with its inverse depth."""
    P = torch.tensor([[0.3, -0.2, 1.7], [-0.5, 0.4, 2.9], [0.05, 0.1, 0.9]], dtype=torch.float64)

    def proj(delta: torch.Tensor) -> torch.Tensor:
        v, om = delta[:3], delta[3:]
        P1 = P + v + torch.linalg.cross(om.expand_as(P), P)
        return _project(P1, K)

    J = torch.autograd.functional.jacobian(proj, torch.zeros(6, dtype=torch.float64))  # (3, 2, 6)
    uv = _project(P, K)
    Q = mf.motion_field_matrix(
        (uv[:, 0] - K[0, 2])[None], (uv[:, 1] - K[0, 3])[None], (1.0 / P[:, 2])[None], K
    )[0]
    assert torch.allclose(Q, J, atol=1e-10)


def test_gradcheck_fit_and_field() -> None:
    h, w = 4, 5
    depth = _depth(h, w)
    inv = (1.0 / depth).requires_grad_(True)
    flow = torch.randn(1, 2, h, w, dtype=torch.float64, requires_grad=True)
    weights = (0.5 + torch.rand(1, 1, h, w, dtype=torch.float64)).requires_grad_(True)
    twist = torch.randn(1, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda r, f, wt: mf.fit_twist(r, f, wt, K), (inv, flow, weights))
    assert torch.autograd.gradcheck(lambda r, t: mf.motion_field(r, t, K), (inv, twist))


def test_covariance_shrinks_with_more_pixels() -> None:
    g = torch.Generator().manual_seed(5)
    twist = torch.tensor([[0.01, 0.0, 0.01, 0.0, 0.002, 0.0]], dtype=torch.float64)
    traces = []
    for n in (8, 16, 32):
        depth = _depth(n, n, 7)
        flow = mf.motion_field(1.0 / depth, twist, K)
        flow = flow + 0.3 * torch.randn(flow.shape, generator=g, dtype=torch.float64)
        est, cov = mf.fit_twist_with_covariance(1.0 / depth, flow, torch.ones(1, 1, n, n, dtype=torch.float64), K)
        assert cov.shape == (1, 6, 6)
        assert torch.allclose(cov, cov.transpose(1, 2))
        assert torch.all(torch.linalg.eigvalsh(cov) > 0)
        traces.append(float(torch.trace(cov[0])))
    assert traces[0] > traces[1] > traces[2]


def test_covariance_matches_monte_carlo() -> None:
    """sigma^2 (Q^T W Q)^-1 predicts the spread of the estimate under i.i.d. pixel noise."""
    g = torch.Generator().manual_seed(11)
    h, w, noise = 10, 12, 0.5
    depth = _depth(h, w, 9)
    twist = torch.tensor([[0.01, -0.01, 0.02, 0.001, 0.002, 0.003]], dtype=torch.float64)
    clean = mf.motion_field(1.0 / depth, twist, K)
    ones = torch.ones(1, 1, h, w, dtype=torch.float64)
    ests, covs = [], []
    for _ in range(400):
        flow = clean + noise * torch.randn(clean.shape, generator=g, dtype=torch.float64)
        est, cov = mf.fit_twist_with_covariance(1.0 / depth, flow, ones, K)
        ests.append(est[0])
        covs.append(cov[0])
    emp = torch.cov(torch.stack(ests).T)
    pred = torch.stack(covs).mean(0)
    ratio = torch.diag(emp) / torch.diag(pred)
    assert torch.all((ratio > 0.75) & (ratio < 1.3)), ratio


def test_shape_errors_are_value_errors() -> None:
    with pytest.raises(ValueError, match="inv_depth"):
        mf.motion_field(torch.ones(1, 4, 4), torch.zeros(1, 6), K)
    with pytest.raises(ValueError, match="twist"):
        mf.motion_field(torch.ones(1, 1, 4, 4), torch.zeros(1, 5), K)
    with pytest.raises(ValueError, match="flow"):
        mf.fit_twist(torch.ones(1, 1, 4, 4), torch.zeros(1, 2, 4, 3), torch.ones(1, 1, 4, 4), K)


def test_numpy_rows_equal_torch_Q() -> None:
    rng = np.random.default_rng(3)
    n = 50
    x, y = rng.uniform(-160, 160, n), rng.uniform(-120, 120, n)
    rho = rng.uniform(0.2, 2.0, n)
    gx, gy = rng.normal(size=n), rng.normal(size=n)
    fx, fy = 290.0, 310.0
    Q = mf.motion_field_matrix(torch.from_numpy(x[None]), torch.from_numpy(y[None]), torch.from_numpy(rho[None]),
                               torch.tensor([[fx, fy, 160.0, 120.0]], dtype=torch.float64))[0].numpy()
    Qt = mf.motion_field_rows_np(x, y, rho, fx, fy)
    assert Qt.shape == (2, 6, n)
    np.testing.assert_allclose(Qt.transpose(2, 0, 1), Q, rtol=1e-12, atol=1e-12)
    # The chain rule of a per-pixel residual with gradient (gx, gy).
    expected = np.einsum("nk,nkj->nj", np.stack([gx, gy], axis=1), Q)
    np.testing.assert_allclose((Qt[0] * gx + Qt[1] * gy).T, expected, rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError):
        mf.motion_field_rows_np(x[:3], y, rho, fx, fy)
