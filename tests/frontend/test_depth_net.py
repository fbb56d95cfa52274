"""DepthNet shapes and output range, and the depth predictor (its losses: tests/cemslam/train/test_depth_losses.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from cemslam.errors import ConfigError
from cemslam.frontend.depth_net import DepthNet, DepthNetConfig
from cemslam.frontend.depth_predictor import BUNDLED_DEPTH_CHECKPOINT, DepthPredictor

SMALL = DepthNetConfig(base_channels=4, max_channels=8, levels=3)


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
    assert torch.allclose(net.depth(x), torch.full_like(log_d, SMALL.depth_max_m), rtol=1e-5)
    with pytest.raises(ValueError, match="divisible by 8"):
        net(torch.rand(1, 3, 12, 24))
    with pytest.raises(ValueError, match="init_depth_m"):
        DepthNetConfig(init_depth_m=20.0)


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
