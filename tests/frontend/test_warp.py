"""Backward warping and rigid flow: exact shifts, out-of-view masks, agreement with projection and MF."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cemslam.frontend.motion_field import motion_field
from cemslam.frontend.warp import backward_warp, rigid_flow
from cemslam.geometry import lie

H, W = 24, 32
K = torch.tensor([[30.0, 29.0, 15.7, 11.4]], dtype=torch.float64)


def _texture(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A smooth analytic texture, intensities in about [0.1, 0.9], evaluated at continuous pixels."""
    return (
        0.5
        + 0.2 * torch.sin(0.31 * u + 0.17 * v)
        + 0.15 * torch.cos(0.23 * v - 0.11 * u + 1.0)
        + 0.05 * torch.sin(0.05 * u * v / 8.0)
    )


def _grid() -> tuple[torch.Tensor, torch.Tensor]:
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return u[None, None], v[None, None]


def _const_flow(du: float, dv: float) -> torch.Tensor:
    flow = torch.zeros(1, 2, H, W, dtype=torch.float64)
    flow[:, 0], flow[:, 1] = du, dv
    return flow


def test_integer_shift_is_exact_and_masks_out_of_view() -> None:
    u, v = _grid()
    img1 = _texture(u, v)
    img0 = _texture(u + 3.0, v - 2.0)
    warped, in_view = backward_warp(img1, _const_flow(3.0, -2.0))
    assert warped.shape == img1.shape and in_view.shape == (1, 1, H, W)
    expected_view = ((u + 3 <= W - 1) & (v - 2 >= 0)).double()
    assert torch.equal(in_view, expected_view)
    m = in_view.bool().expand_as(warped)
    assert torch.allclose(warped[m], img0[m], atol=1e-12, rtol=0)
    assert in_view[..., :, W - 3 :].sum() == 0 and in_view[..., :2, :].sum() == 0


def test_zero_flow_is_identity() -> None:
    u, v = _grid()
    img = torch.cat([_texture(u, v), _texture(v, u)], dim=1)  # two channels
    warped, in_view = backward_warp(img, torch.zeros(1, 2, H, W, dtype=torch.float64))
    assert torch.allclose(warped, img, atol=1e-13) and bool(in_view.all())


def test_subpixel_shift_within_interpolation_error() -> None:
    u, v = _grid()
    img1 = _texture(u, v)
    img0 = _texture(u + 1.3, v - 0.6)
    warped, in_view = backward_warp(img1, _const_flow(1.3, -0.6))
    m = in_view.bool()
    err = (warped - img0).abs()[m]
    unwarped = (img1 - img0).abs()[m]
    assert err.max() < 4e-3  # bilinear error <= max|h''| / 8
    assert unwarped.mean() > 20 * err.mean()


def test_out_of_view_samples_flagged() -> None:
    flow = _const_flow(5.0, 0.0)
    flow[:, 1, 0, 0] = -0.5  # a single pixel sampled above the top row
    _, in_view = backward_warp(torch.rand(1, 1, H, W, dtype=torch.float64), flow)
    assert in_view[0, 0, :, W - 5 :].sum() == 0
    assert in_view[0, 0, 1:, : W - 5].all()
    assert in_view[0, 0, 0, 0] == 0 and in_view[0, 0, 0, 1] == 1


def test_float32_and_mixed_dtypes() -> None:
    img = torch.rand(2, 3, H, W)
    warped, in_view = backward_warp(img, torch.zeros(2, 2, H, W))
    assert warped.dtype == torch.float32 and in_view.dtype == torch.float32
    assert torch.allclose(warped, img, atol=1e-6)
    warped64, _ = backward_warp(img, torch.zeros(2, 2, H, W, dtype=torch.float64))
    assert warped64.dtype == torch.float64


def _depth(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 0.8 + 2.5 * torch.rand(1, 1, H, W, generator=g, dtype=torch.float64)


def test_rigid_flow_equals_direct_projection() -> None:
    depth = _depth()
    T = lie.se3_exp(np.array([0.05, -0.03, 0.08, 0.02, -0.04, 0.03]))
    flow, valid = rigid_flow(depth, torch.tensor(T)[None], K)
    assert flow.shape == (1, 2, H, W) and valid.shape == (1, 1, H, W) and bool(valid.all())
    fx, fy, cx, cy = K[0].numpy()
    z = depth[0, 0].numpy()
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    P = np.stack([(uu - cx) / fx * z, (vv - cy) / fy * z, z], axis=-1)
    Pc = P @ T[:3, :3].T + T[:3, 3]
    du = fx * Pc[..., 0] / Pc[..., 2] + cx - uu
    dv = fy * Pc[..., 1] / Pc[..., 2] + cy - vv
    np.testing.assert_allclose(flow[0, 0].numpy(), du, atol=1e-10, rtol=0)
    np.testing.assert_allclose(flow[0, 1].numpy(), dv, atol=1e-10, rtol=0)


def test_rigid_flow_matches_motion_field_to_first_order() -> None:
    depth = _depth(1)
    xi = np.array([0.012, -0.007, 0.02, 0.003, -0.011, 0.006])
    errors = []
    for s in (1.0, 0.1, 0.01):
        twist = torch.tensor(s * xi)[None]
        mf = motion_field(1.0 / depth, twist, K)
        rf, _ = rigid_flow(depth, torch.tensor(lie.se3_exp(s * xi))[None], K)
        errors.append(float((rf - mf).abs().max()))
        assert errors[-1] < 0.05 * float(mf.abs().max())
    # the difference is second order: 10x smaller motion, ~100x smaller difference
    assert 50 < errors[0] / errors[1] < 200 and 50 < errors[1] / errors[2] < 200


def test_rigid_flow_invalid_points() -> None:
    depth = _depth(2)
    depth[0, 0, 3, 4] = 0.0
    depth[0, 0, 5, 6] = float("nan")
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 2, 3] = -2.0  # points nearer than 2 m end up behind the camera
    T.requires_grad_(True)
    flow, valid = rigid_flow(depth, T, K)
    expected = (depth > 2.0).double()
    assert torch.equal(valid, expected)
    assert valid[0, 0, 3, 4] == 0 and valid[0, 0, 5, 6] == 0
    assert torch.all(flow[(valid == 0).expand_as(flow)] == 0)
    assert 0 < valid.sum() < H * W
    flow.abs().sum().backward()
    assert torch.isfinite(T.grad).all()


def test_shape_errors() -> None:
    img = torch.rand(1, 1, H, W)
    with pytest.raises(ValueError):
        backward_warp(img, torch.zeros(1, 2, H, W + 1))
    with pytest.raises(ValueError):
        backward_warp(img[0], torch.zeros(1, 2, H, W))
    with pytest.raises(ValueError):
        backward_warp(torch.rand(1, 1, 1, W), torch.zeros(1, 2, 1, W))
    with pytest.raises(ValueError):
        rigid_flow(torch.ones(1, 2, H, W), torch.eye(4)[None], K.float())
    with pytest.raises(ValueError):
        rigid_flow(torch.ones(1, 1, H, W), torch.eye(4), K.float())
    with pytest.raises(ValueError):
        rigid_flow(torch.ones(1, 1, H, W), torch.eye(4)[None], K.float()[:, :3])
