"""DepthNet shapes and output range, the depth losses (scale invariance, masking, gradients), metrics, predictor."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cemslam.errors import ConfigError
from cemslam.frontend.depth_losses import (
    DepthLossWeights,
    berhu_loss,
    depth_losses,
    depth_metrics,
    scale_invariant_loss,
    valid_mask,
)
from cemslam.frontend.depth_net import DepthNet, DepthNetConfig
from cemslam.frontend.depth_predictor import BUNDLED_DEPTH_CHECKPOINT, DepthPredictor

SMALL = DepthNetConfig(base_channels=4, max_channels=8, levels=3)


def _depth_pair(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    gt = 0.5 + 3.0 * torch.rand(2, 1, 12, 16, generator=g)
    pred = gt * torch.exp(0.3 * torch.randn(2, 1, 12, 16, generator=g))
    return pred, gt


def test_net_shapes_range_and_initial_depth() -> None:
    torch.manual_seed(0)
    net = DepthNet(SMALL).eval()
    x = torch.rand(2, 3, 16, 24)
    log_d = net(x)
    assert log_d.shape == (2, 1, 16, 24)
    # The head starts at zero weights: the untrained network predicts init_depth_m everywhere.
    assert torch.allclose(net.depth(x), torch.full_like(log_d, SMALL.init_depth_m), atol=1e-5)
    with torch.no_grad():
        net.head.bias.fill_(100.0)
    assert torch.allclose(net.depth(x), torch.full_like(log_d, SMALL.max_depth_m), rtol=1e-5)
    with pytest.raises(ValueError, match="divisible by 8"):
        net(torch.rand(1, 3, 12, 24))
    with pytest.raises(ValueError, match="init_depth_m"):
        DepthNetConfig(init_depth_m=20.0)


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


def _write_checkpoint(path: Path, cfg: DepthNetConfig, width: int, height: int) -> Path:
    torch.manual_seed(0)
    net = DepthNet(cfg)
    torch.save({"model": {k: v.half() if v.is_floating_point() else v for k, v in net.state_dict().items()},
                "config": {"model": "depthnet", "width": width, "height": height, "net": dataclasses.asdict(cfg)},
                "step": 0}, path)
    return path


def test_predictor_returns_full_resolution_metres(tmp_path: Path) -> None:
    pred = DepthPredictor(_write_checkpoint(tmp_path / "d.pt", SMALL, 32, 24))
    rgb = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    depth = pred(rgb)
    assert depth.shape == (60, 80) and depth.dtype == np.float32
    assert np.allclose(depth, SMALL.init_depth_m, atol=1e-3)
    assert pred.predict_small(rgb).shape == (24, 32)
    with pytest.raises(ValueError, match="uint8"):
        pred(rgb.astype(np.float32))


def test_predictor_rejects_bad_checkpoints(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        DepthPredictor(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="cannot read"):
        DepthPredictor(tmp_path / "junk.pt")
    torch.save({"model": {}, "config": {"model": "cemnet"}}, tmp_path / "flow.pt")
    with pytest.raises(ConfigError, match="not a depth network"):
        DepthPredictor(tmp_path / "flow.pt")


@pytest.mark.skipif(not BUNDLED_DEPTH_CHECKPOINT.is_file(), reason="no bundled depth checkpoint")
def test_bundled_checkpoint_is_small_and_loads() -> None:
    assert BUNDLED_DEPTH_CHECKPOINT.stat().st_size < 3_000_000
    pred = DepthPredictor()
    depth = pred(np.full((48, 64, 3), 128, np.uint8))
    assert depth.shape == (48, 64) and np.all(depth > 0) and np.all(np.isfinite(depth))
