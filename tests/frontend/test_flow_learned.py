"""The learned flow source loads checkpoints in ``cemslam train``'s format and plugs into the front end."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cemslam.errors import ConfigError
from cemslam.frontend.flow_learned import LearnedFlow
from cemslam.frontend.flow_net import FlowNet, FlowNetConfig
from cemslam.frontend.odometry import OdometryConfig, RgbdOdometry


def _checkpoint(path: Path, width: int = 64, height: int = 48) -> Path:
    torch.manual_seed(0)
    cfg = FlowNetConfig()
    net = FlowNet(cfg)
    torch.save({"model": net.state_dict(), "step": 0,
                "config": {"model": "cemnet", "flownet": dataclasses.asdict(cfg), "width": width, "height": height}},
               path)
    return path


def test_flow_shape_and_units(tmp_path: Path) -> None:
    flow_src = LearnedFlow(_checkpoint(tmp_path / "c.pt"))
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    flow = flow_src(a, a)
    assert flow.shape == (120, 160, 2) and flow.dtype == np.float32
    # The net runs at 64x48: its flow is rescaled to input pixels (x2.5 in both axes here).
    with torch.no_grad():
        small = flow_src.net(flow_src._tensor(a), flow_src._tensor(a))[0][0]
    assert float(np.abs(flow).mean()) == pytest.approx(2.5 * float(small.abs().mean()), rel=0.1)


def test_bad_checkpoints_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        LearnedFlow(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="cannot read"):
        LearnedFlow(junk)
    other = tmp_path / "posenet.pt"
    torch.save({"model": {}, "config": {"model": "posenet"}}, other)
    with pytest.raises(ConfigError, match="not a CeMNet"):
        LearnedFlow(other)


def test_odometry_uses_the_learned_flow(tmp_path: Path) -> None:
    odo = RgbdOdometry(OdometryConfig(method="cemnet", checkpoint=str(_checkpoint(tmp_path / "c.pt"))))
    rng = np.random.default_rng(1)
    noise = rng.random((96, 128, 3)).astype(np.float32)
    rgb = np.clip(cv2.GaussianBlur(noise, (0, 0), 3.0) * 255 * 4 - 300, 0, 255).astype(np.uint8)  # smooth texture
    depth = np.full((96, 128), 2.0, np.float32)
    K = np.array([100.0, 100.0, 63.5, 47.5])
    ref = odo.prepare(rgb, depth, K)
    assert ref.rgb is not None and ref.rgb.shape == (96, 128, 3)
    res = odo.track(ref, odo.prepare(rgb, depth, K))
    # Identical frames: whatever the untrained net says, the refinement finds (almost) no motion.
    assert res.quality.ok
    assert np.linalg.norm(res.T_ref_cur[:3, 3]) < 1e-3
