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
    assert flow_src(a, a).shape == (120, 160, 2)
    flow = flow_src._flow(a, a, (64, 48))  # (one pass)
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


def test_compose_homography() -> None:
    from cemslam.frontend.flow_learned import compose_homography

    rng = np.random.default_rng(0)
    residual = rng.normal(size=(6, 8, 2)).astype(np.float32)
    np.testing.assert_allclose(compose_homography(np.eye(3), residual), residual, atol=1e-5)
    H = np.array([[1.0, 0.02, 3.0], [-0.01, 1.0, -2.0], [1e-4, 0.0, 1.0]])
    flow = compose_homography(H, np.zeros((6, 8, 2), np.float32))
    x, y = 5.0, 4.0
    p = H @ [x, y, 1.0]
    np.testing.assert_allclose(flow[4, 5], [p[0] / p[2] - x, p[1] / p[2] - y], rtol=1e-5)


def test_bundled_network_measures_a_fast_rotation_coarse_to_fine(sample_dir: Path) -> None:
    """A rotating camera's flow of ~15 px (320 px wide): the coarse-to-fine flow is within a pixel or two where one
    pass of the network at its resolution falls short by more than half of it (measured: 1.0 px against 9.0)."""
    rgb0 = cv2.cvtColor(cv2.imread(str(sorted((sample_dir / "rgb").iterdir())[0])), cv2.COLOR_BGR2RGB)
    h, w = rgb0.shape[:2]
    f = 0.9 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    a = np.radians(3.0)  # about the camera's y axis: ~0.05 f = 15 px sideways
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    H = K @ R @ np.linalg.inv(K)  # pixel of rgb0 -> pixel of rgb1
    rgb1 = cv2.warpPerspective(rgb0, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    from cemslam.frontend.flow_learned import compose_homography

    truth = compose_homography(H, np.zeros((h, w, 2), np.float32))
    inner = (slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))  # (away from the replicated border)
    assert float(np.median(np.linalg.norm(truth[inner], axis=-1))) > 14.0
    net = LearnedFlow()
    one_pass = net._flow(rgb0, rgb1, (net.width, net.height))
    err_one = float(np.median(np.linalg.norm((one_pass - truth)[inner], axis=-1)))
    err_c2f = float(np.median(np.linalg.norm((net(rgb0, rgb1) - truth)[inner], axis=-1)))
    assert err_c2f < 2.0 and err_c2f < 0.25 * err_one, (err_c2f, err_one)
