"""Net_POSE: output shape and scale, input validation, gradients, overfitting a known twist, determinism."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from cemslam.frontend.flow_net import count_parameters
from cemslam.frontend.pose_net import PoseNet, PoseNetConfig
from cemslam.geometry.lie import se3_exp, se3_inv

H, W = 48, 64


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """One intra-op thread: OpenMP spinning on a shared, busy machine makes tiny multi-threaded steps very slow."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _inputs(b: int = 1, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    rgb0, rgb1 = torch.rand(b, 3, H, W, generator=g), torch.rand(b, 3, H, W, generator=g)
    d0, d1 = 0.3 + torch.rand(b, 1, H, W, generator=g), 0.3 + torch.rand(b, 1, H, W, generator=g)
    return rgb0, rgb1, d0, d1


def _net(**kw: object) -> PoseNet:
    torch.manual_seed(0)
    return PoseNet(PoseNetConfig(base_channels=8, levels=4, **kw))  # type: ignore[arg-type]


def test_output_shape_and_small_initial_prediction() -> None:
    net = _net()
    out = net(*_inputs(b=3))
    assert out.shape == (3, 6) and out.dtype == torch.float32
    assert out[:, :3].abs().max() < 0.05 and out[:, 3:].abs().max() < 0.05  # metres, radians
    wide = _net(translation_scale=1.0, rotation_scale=2.0)
    raw = wide(*_inputs(b=3))
    assert torch.allclose(out * 100.0, raw * torch.tensor([1.0, 1, 1, 0.5, 0.5, 0.5]), atol=1e-5)


def test_twist_is_T_cur_ref_and_exp_gives_a_rigid_transform() -> None:
    twist = _net()(*_inputs())[0].detach().double().numpy()
    T_cur_ref = se3_exp(twist)
    T_ref_cur = se3_inv(T_cur_ref)
    assert np.allclose(T_cur_ref @ T_ref_cur, np.eye(4), atol=1e-12)
    assert np.allclose(np.linalg.det(T_cur_ref[:3, :3]), 1.0)


def test_bad_inputs_raise() -> None:
    net = _net()
    rgb0, rgb1, d0, d1 = _inputs()
    with pytest.raises(ValueError):
        net(rgb0, rgb1)  # use_depth=True needs depth
    with pytest.raises(ValueError):
        net(rgb0, rgb1[..., :40], d0, d1)
    with pytest.raises(ValueError):
        net(rgb0[:, :1], rgb1[:, :1], d0, d1)
    with pytest.raises(ValueError):
        net(rgb0, rgb1, d0, d1[:, :, :40])
    with pytest.raises(ValueError):
        net(rgb0[..., :8, :8], rgb1[..., :8, :8], d0[..., :8, :8], d1[..., :8, :8])  # smaller than 2**levels
    for kw in ({"translation_scale": 0.0}, {"rotation_scale": -1.0}, {"levels": 0}, {"base_channels": 0}):
        with pytest.raises(ValueError):
            PoseNetConfig(**kw)  # type: ignore[arg-type]


def test_use_depth_changes_input_channels() -> None:
    rgbd, rgb = _net(), _net(use_depth=False)
    assert rgbd.in_channels == 8 and rgb.in_channels == 6
    assert rgbd.encoder[0][0][0].in_channels == 8 and rgb.encoder[0][0][0].in_channels == 6
    assert count_parameters(rgbd) > count_parameters(rgb)
    rgb0, rgb1, d0, d1 = _inputs()
    assert not torch.equal(rgbd(rgb0, rgb1, d0, d1), rgbd(rgb0, rgb1, d0 * 2.0, d1))
    assert torch.equal(rgb(rgb0, rgb1), rgb(rgb0, rgb1, d0, d1))


def test_gradients_reach_all_parameters() -> None:
    net = _net()
    net(*_inputs(b=2)).square().sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name


def test_overfits_a_known_twist() -> None:
    net = _net()
    inputs = _inputs()
    target = torch.tensor([[0.03, -0.02, 0.05, 0.01, -0.015, 0.02]])
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    with torch.no_grad():
        first = float((net(*inputs) - target).abs().mean())
    for _ in range(150):
        opt.zero_grad()
        ((net(*inputs) - target) / 0.01).square().mean().backward()
        opt.step()
    with torch.no_grad():
        last = float((net(*inputs) - target).abs().mean())
    assert last < first / 20.0, (first, last)


def test_deterministic_with_seed() -> None:
    n1, n2 = _net(), _net()
    for p1, p2 in zip(n1.parameters(), n2.parameters(), strict=True):
        assert torch.equal(p1, p2)
    inputs = _inputs()
    assert torch.equal(n1(*inputs), n2(*inputs))
