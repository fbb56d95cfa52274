"""The depth network's losses (scale invariance, masking, gradients into DepthNet) and its error metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cemslam.frontend.depth_net import DepthNet, DepthNetConfig
from cemslam.train.depth_losses import (
    DepthLossWeights,
    berhu_loss,
    depth_losses,
    depth_metrics,
    scale_invariant_loss,
    valid_mask,
)

SMALL = DepthNetConfig(base_channels=4, max_channels=8, levels=3)


def _depth_pair(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    gt = 0.5 + 3.0 * torch.rand(2, 1, 12, 16, generator=g)
    pred = gt * torch.exp(0.3 * torch.randn(2, 1, 12, 16, generator=g))
    return pred, gt


def test_scale_invariant_loss_is_invariant_to_a_global_scale() -> None:
    pred, gt = _depth_pair()
    base = scale_invariant_loss(pred.log(), gt)
    assert float(base) > 1e-3
    for s in (0.25, 3.0):
        assert math.isclose(float(scale_invariant_loss((s * pred).log(), gt)), float(base), rel_tol=1e-4)
    # A per-pixel change of shape is not invariant; lambda < 1 is not scale invariant.
    assert float(scale_invariant_loss((pred * (1 + torch.rand_like(pred))).log(), gt)) > float(base) + 1e-3
    assert float(scale_invariant_loss((3 * pred).log(), gt, lam=0.5)) > float(scale_invariant_loss(pred.log(), gt,
                                                                                                    lam=0.5))


def test_losses_are_zero_for_a_perfect_prediction() -> None:
    _, gt = _depth_pair()
    assert float(scale_invariant_loss(gt.log(), gt)) == pytest.approx(0.0, abs=1e-10)
    assert float(berhu_loss(gt, gt)) == pytest.approx(0.0, abs=1e-10)
    # The metric term is not scale invariant: it fixes the absolute scale.
    assert float(berhu_loss(2 * gt, gt)) > 0.5


def test_masking_ignores_invalid_pixels() -> None:
    pred, gt = _depth_pair()
    gt_holes = gt.clone()
    gt_holes[:, :, :4] = 0.0  # no sensor reading
    gt_holes[0, 0, 5, 5] = float("nan")
    mask = valid_mask(gt_holes)
    assert not bool(mask[:, :, :4].any()) and not bool(mask[0, 0, 5, 5])
    wild = pred.clone()
    wild[~mask] = 1e3  # anything at invalid pixels
    for fn, p in ((scale_invariant_loss, lambda x: x.log()), (berhu_loss, lambda x: x)):
        a, b = fn(p(pred), gt_holes), fn(p(wild), gt_holes)
        assert torch.isfinite(a) and float(a) == pytest.approx(float(b), rel=1e-6)
    # An explicit mask is combined with the sensor's validity.
    extra = torch.zeros_like(mask)
    extra[:, :, 8:] = True
    wild[:, :, :8] = 5.0
    assert float(berhu_loss(wild, gt_holes, extra)) == pytest.approx(float(berhu_loss(pred, gt_holes, extra)))
    # No valid pixel at all: zero, still differentiable.
    empty = pred.clone().requires_grad_(True)
    loss = scale_invariant_loss(empty.log(), torch.zeros_like(gt)) + berhu_loss(empty, torch.zeros_like(gt))
    loss.backward()
    assert float(loss.detach()) == 0.0 and empty.grad is not None and float(empty.grad.abs().sum()) == 0.0


def test_gradients_flow_into_the_network() -> None:
    torch.manual_seed(0)
    net = DepthNet(SMALL)
    with torch.no_grad():  # the head starts at zero (constant depth), which blocks gradients to the body
        net.head.weight.normal_(0.0, 0.1)
    x = torch.rand(2, 3, 16, 24)
    gt = 1.0 + torch.rand(2, 1, 16, 24)
    gt[:, :, :2] = 0.0
    terms = depth_losses(net(x), gt, valid_mask(gt), DepthLossWeights())
    assert set(terms) == {"si", "metric", "total"}
    terms["total"].backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert float(net.head.weight.grad.abs().sum()) > 0
    assert float(net.encoder[0][0][0].weight.grad.abs().sum()) > 0


def test_depth_metrics_known_values() -> None:
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])
    pred = np.array([[1.1, 2.0], [2.0, 9.0]])  # the last pixel is invalid (gt 0)
    m = depth_metrics(pred, gt)
    assert m["n_pixels"] == 3
    assert m["abs_rel"] == pytest.approx((0.1 + 0.0 + 0.5) / 3)
    assert m["rmse_m"] == pytest.approx(math.sqrt((0.01 + 0 + 4) / 3))
    assert m["delta1"] == pytest.approx(2 / 3)
    assert depth_metrics(pred, np.zeros_like(gt))["n_pixels"] == 0
    with pytest.raises(ValueError, match="shape"):
        depth_metrics(pred, gt[:1])
