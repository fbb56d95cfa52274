"""CeMNet losses: zero at the truth, positive when perturbed, gradients reach the flow through MF†."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cemslam.frontend.motion_field import motion_field
from cemslam.frontend.se3_torch import se3_exp
from cemslam.frontend.warp import rigid_flow
from cemslam.geometry import lie
from cemslam.train.losses import (
    LossWeights,
    cemnet_losses,
    loss_mf,
    loss_of,
    loss_op,
    loss_rot,
    loss_smooth,
    loss_trans,
    pose_warp_loss,
)

H, W = 24, 32
K = torch.tensor([[30.0, 29.0, 15.7, 11.4]], dtype=torch.float64)
TWIST = torch.tensor([[0.03, -0.02, 0.04, 0.01, -0.02, 0.015]], dtype=torch.float64)


def _grid(h: int = H, w: int = W) -> tuple[torch.Tensor, torch.Tensor]:
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    return u[None, None], v[None, None]


def _smooth_texture(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return 0.5 + 0.2 * torch.sin(0.31 * u + 0.17 * v) + 0.15 * torch.cos(0.23 * v - 0.11 * u + 1.0)


def _bilinear_texture(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear in (u, v): bilinear interpolation reproduces it exactly, so warps are exact."""
    return 0.1 + 0.02 * u + 0.03 * v + 0.001 * u * v


def _scene(seed: int = 0, h: int = H, w: int = W) -> tuple[torch.Tensor, torch.Tensor]:
    """A smooth depth (metres) with a few invalid pixels, and its validity mask P_t."""
    u, v = _grid(h, w)
    depth = 1.5 + 0.5 * torch.sin(0.2 * u + 0.1 * v + seed) + 0.3 * torch.cos(0.15 * v)
    valid = torch.ones_like(depth)
    valid[..., 2, 3] = valid[..., h - 3, w - 5] = 0.0
    return depth * valid, valid


def _inv(depth: torch.Tensor) -> torch.Tensor:
    return torch.where(depth > 0, 1.0 / depth.clamp_min(1e-9), torch.zeros_like(depth))


def _synth(texture, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``img1 = texture`` on the grid and ``img0(x) = texture(x + flow(x))``, so ``W(img1, flow) = img0``."""
    u, v = _grid(flow.shape[2], flow.shape[3])
    img1 = texture(u, v).expand(flow.shape[0], 1, -1, -1).clone()
    return texture(u + flow[:, 0:1], v + flow[:, 1:2]), img1


def test_loss_of_zero_for_known_shift_and_masks() -> None:
    flow = torch.zeros(1, 2, H, W, dtype=torch.float64)
    flow[:, 0], flow[:, 1] = 1.3, -0.6
    img0, img1 = _synth(_bilinear_texture, flow)
    assert float(loss_of(img0, img1, flow)) < 1e-12
    img0s, img1s = _synth(_smooth_texture, flow)
    small = float(loss_of(img0s, img1s, flow))
    assert small < 4e-3 and float(loss_of(img0s, img1s, torch.zeros_like(flow))) > 20 * small
    # a mask restricts the mean: corrupt the left half of img0 and mask it out
    corrupted = img0.clone()
    corrupted[..., : W // 2] += 1.0
    mask = torch.zeros(1, 1, H, W, dtype=torch.bool)
    mask[..., W // 2 :] = True
    assert float(loss_of(corrupted, img1, flow, mask)) < 1e-12
    assert float(loss_of(corrupted, img1, flow)) > 0.3


def test_loss_mf_zero_for_exact_motion_field() -> None:
    depth, valid = _scene()
    inv_depth = _inv(depth)
    flow = motion_field(inv_depth, TWIST, K)
    assert 0.5 < float(flow.abs().max()) < 5.0
    img0, img1 = _synth(_bilinear_texture, flow)
    # invalid-depth pixels get garbage in img0; P_t masks them
    img0 = torch.where(valid > 0, img0, torch.full_like(img0, 5.0))
    assert float(loss_mf(img0, img1, inv_depth, TWIST, K, valid)) < 1e-12
    assert float(loss_mf(img0, img1, inv_depth, 0.5 * TWIST, K, valid)) > 1e-3
    img0s, img1s = _synth(_smooth_texture, flow)
    true = float(loss_mf(img0s, img1s, inv_depth, TWIST, K, valid))
    wrong = float(loss_mf(img0s, img1s, inv_depth, torch.zeros_like(TWIST), K, valid))
    assert true < 4e-3 and wrong > 10 * true


def test_loss_op_zero_on_motion_fields_only() -> None:
    depth, valid = _scene(1)
    inv_depth = _inv(depth)
    flow = motion_field(inv_depth, TWIST, K)
    # pixels with zero weight may hold anything
    flow_outliers = torch.where(valid > 0, flow, torch.full_like(flow, 40.0))
    assert float(loss_op(flow_outliers, inv_depth, valid, K)) < 1e-10
    g = torch.Generator().manual_seed(0)
    noisy = flow + 0.1 * torch.randn(flow.shape, generator=g, dtype=torch.float64)
    assert float(loss_op(noisy, inv_depth, valid, K)) > 0.05


def test_supervised_losses_zero_and_known_offsets() -> None:
    T = se3_exp(torch.tensor([[0.1, 0.2, -0.1, 0.3, -0.2, 0.1], [0.0, -0.1, 0.2, -0.1, 0.05, 0.4]], dtype=torch.float64))
    assert float(loss_trans(T, T)) < 1e-15
    assert float(loss_rot(T, T)) < 2e-6  # floor sqrt(2 eps) of the gradient-safe clamp
    # T_gt = T_pred D  =>  R^d = D
    axes = np.array([[1.0, 2.0, -1.0], [0.0, 1.0, 0.0]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles, trans = np.array([0.2, 0.5]), np.array([[0.1, -0.2, 0.05], [0.0, 0.3, 0.4]])
    D = np.stack([lie.make_T(lie.so3_exp(angles[i] * axes[i]), trans[i]) for i in range(2)])
    T_gt = T @ torch.tensor(D)
    assert abs(float(loss_trans(T, T_gt)) - np.linalg.norm(trans, axis=1).mean()) < 1e-12
    assert abs(float(loss_rot(T, T_gt)) - angles.mean()) < 1e-9
    # finite gradients at the identity offset
    Tp = T.clone().requires_grad_(True)
    (loss_trans(Tp, T) + loss_rot(Tp, T)).backward()
    assert torch.isfinite(Tp.grad).all()
    with pytest.raises(ValueError):
        loss_trans(T, T[:1])


def _tiny_case() -> tuple[torch.Tensor, ...]:
    h, w = 6, 8
    k = torch.tensor([[8.0, 8.0, 3.6, 2.4]], dtype=torch.float64)
    depth, valid = _scene(2, h, w)
    inv_depth = _inv(depth)
    twist = torch.tensor([[0.05, -0.03, 0.04, 0.02, -0.03, 0.02]], dtype=torch.float64)
    flow_true = motion_field(inv_depth, twist, k)
    img0, img1 = _synth(_smooth_texture, flow_true)
    g = torch.Generator().manual_seed(3)
    flow = flow_true + 0.05 * torch.randn(flow_true.shape, generator=g, dtype=torch.float64)
    return img0, img1, flow, inv_depth, valid, k, twist


def test_cemnet_losses_gradients_reach_flow_through_mf_dagger() -> None:
    img0, img1, flow, inv_depth, valid, k, twist = _tiny_case()
    flow = flow.clone().requires_grad_(True)
    out = cemnet_losses(img0, img1, flow, inv_depth, valid, k, LossWeights())
    out["mf"].backward()
    assert flow.grad is not None and float(flow.grad.abs().sum()) > 0
    assert not out["twist"].requires_grad

    def mf_of_flow(f: torch.Tensor) -> torch.Tensor:
        return cemnet_losses(img0, img1, f, inv_depth, valid, k, LossWeights())["mf"]

    def total_of_flow(f: torch.Tensor) -> torch.Tensor:
        T_gt = se3_exp(twist)
        return cemnet_losses(img0, img1, f, inv_depth, valid, k, LossWeights(smooth=0.1), T_gt=T_gt)["total"]

    f = flow.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(mf_of_flow, (f,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(total_of_flow, (f,), eps=1e-6, atol=1e-6)


def test_cemnet_losses_dict_total_and_supervision() -> None:
    depth, valid = _scene(3)
    inv_depth = _inv(depth).expand(2, 1, H, W).clone()
    valid = valid.expand(2, 1, H, W).clone()
    k = K.expand(2, 4)
    twists = torch.cat([TWIST, -0.5 * TWIST])
    flow = motion_field(inv_depth, twists, k)
    img0, img1 = _synth(_bilinear_texture, flow)
    T_gt = se3_exp(twists)
    weights = LossWeights(smooth=0.2)
    out = cemnet_losses(img0, img1, flow, inv_depth, valid, k, weights, T_gt=T_gt)
    assert set(out) == {"of", "mf", "op", "trans", "rot", "smooth", "total", "twist"}
    assert torch.allclose(out["twist"], twists, atol=1e-10)
    for name in ("of", "mf", "op", "trans"):
        assert float(out[name]) < 1e-10, name
    assert float(out["rot"]) < 2e-6
    expected = sum(getattr(weights, n) * out[n] for n in ("of", "mf", "op", "trans", "rot", "smooth"))
    assert torch.allclose(out["total"], expected, atol=1e-14)
    # a wrong ground truth on sample 1 only counts when sample 1 is supervised
    T_bad = T_gt.clone()
    T_bad[1, :3, 3] += torch.tensor([0.3, 0.0, 0.4], dtype=torch.float64)
    args = (img0, img1, flow, inv_depth, valid, k, weights)
    sup0 = cemnet_losses(*args, T_gt=T_bad, supervised_mask=torch.tensor([True, False]))
    both = cemnet_losses(img0, img1, flow, inv_depth, valid, k, weights, T_gt=T_bad)
    assert float(sup0["trans"]) < 1e-10
    assert abs(float(both["trans"]) - 0.25) < 1e-9  # mean of 0 and 0.5 m
    none = cemnet_losses(*args, T_gt=T_bad, supervised_mask=torch.tensor([False, False]))
    assert float(none["trans"]) == 0.0 and float(none["rot"]) == 0.0
    with pytest.raises(ValueError):
        cemnet_losses(img0, img1, flow, inv_depth, valid, k, weights, T_gt=T_gt[:1])


def test_pose_warp_loss_zero_at_true_pose() -> None:
    depth, _ = _scene(4)
    T = torch.tensor(lie.se3_exp(np.array([0.03, -0.02, 0.05, 0.02, -0.01, 0.03])))[None]
    flow, valid = rigid_flow(depth, T, K)
    img0, img1 = _synth(_bilinear_texture, flow)
    assert float(pose_warp_loss(img0, img1, depth, T, K)) < 1e-12
    assert float(pose_warp_loss(img0, img1, depth, torch.eye(4, dtype=torch.float64)[None], K)) > 1e-2
    nudge = se3_exp(torch.tensor([[0.01, 0.0, -0.01, 0.0, 0.005, 0.0]], dtype=torch.float64))
    Tg = (nudge @ T).requires_grad_(True)
    pose_warp_loss(img0, img1, depth, Tg, K).backward()
    assert torch.isfinite(Tg.grad).all() and float(Tg.grad.abs().sum()) > 0


def test_loss_smooth_and_weights() -> None:
    u, v = _grid()
    img = _smooth_texture(u, v)
    const = torch.ones(1, 2, H, W, dtype=torch.float64)
    assert float(loss_smooth(const, img)) == 0.0
    g = torch.Generator().manual_seed(5)
    noisy = torch.randn(1, 2, H, W, generator=g, dtype=torch.float64)
    flat, edgy = loss_smooth(noisy, torch.zeros_like(img)), loss_smooth(noisy, 10.0 * img)
    assert float(flat) > float(edgy) > 0
    with pytest.raises(ValueError):
        LossWeights(of=-1.0)
