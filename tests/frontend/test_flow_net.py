"""Net_OF: shapes at every scale, unit consistency between scales, input validation, training behaviour."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from cemslam.frontend.flow_net import FlowNet, FlowNetConfig, count_parameters, pad_to_multiple

H, W = 48, 64


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """One intra-op thread: tiny convs gain nothing from more, and OpenMP spinning on a shared, busy machine
    makes multi-threaded steps up to ~100x slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _pair(b: int = 1, h: int = H, w: int = W, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g)


def _small(**kw: object) -> FlowNet:
    torch.manual_seed(0)
    return FlowNet(FlowNetConfig(base_channels=8, **kw))  # type: ignore[arg-type]


@pytest.mark.parametrize("levels", [1, 3, 4])
def test_output_shapes_every_scale(levels: int) -> None:
    net = _small(levels=levels)
    a, b = _pair(b=2)
    flows, conf = net(a, b, return_confidence=True)
    assert len(flows) == levels + 1
    for k, f in enumerate(flows):
        assert f.shape == (2, 2, H // 2**k, W // 2**k)
        assert f.dtype == torch.float32 and torch.isfinite(f).all()
    assert conf.shape == (2, 1, H, W)
    assert ((conf > 0) & (conf < 1)).all()
    assert isinstance(net(a, b), list)


def test_pixel_units_consistent_between_scales() -> None:
    """With zero heads except a constant coarsest bias, the flow is constant and flow_0 == 2**k flow_k."""
    net = _small(levels=4, max_displacement_px=32.0)
    with torch.no_grad():
        for head in net.heads:
            head.weight.zero_()
            head.bias.zero_()
        net.heads[4].bias.copy_(torch.tensor([0.3, -0.2]))
    flows = net(*_pair())
    expected = 32.0 * torch.tanh(torch.tensor([0.3, -0.2]))
    for k, f in enumerate(flows):
        assert torch.allclose(f * 2**k, expected.view(1, 2, 1, 1).expand_as(f), atol=1e-5)


def test_output_is_bounded_by_max_displacement() -> None:
    net = _small(levels=2, max_displacement_px=10.0)
    with torch.no_grad():
        net.heads[2].bias.fill_(50.0)
    flows = net(*_pair())
    for k, f in enumerate(flows):
        assert (f.abs() <= 10.0 / 2**k + 1e-4).all()
        assert f.abs().max() > 0.99 * 10.0 / 2**k


def test_bad_inputs_raise() -> None:
    net = _small(levels=3)
    a, b = _pair()
    with pytest.raises(ValueError):
        net(a[..., :44, :], b[..., :44, :])  # 44 is not divisible by 8
    with pytest.raises(ValueError):
        net(a, b[..., :, :56])  # shapes differ
    with pytest.raises(ValueError):
        net(a[:, :2], b[:, :2])  # 2 channels
    with pytest.raises(ValueError):
        net(a[0], b[0])  # no batch axis
    with pytest.raises(ValueError):
        net((a * 255).to(torch.uint8), b)
    depth_net = _small(levels=3, use_depth=True)
    with pytest.raises(ValueError):
        depth_net(a, b)  # depth missing
    with pytest.raises(ValueError):
        depth_net(a, b, torch.rand(1, 1, H, W), torch.rand(1, 2, H, W))


@pytest.mark.parametrize(
    "kw",
    [{"base_channels": 1}, {"levels": 0}, {"levels": 2.0}, {"max_displacement_px": 0.0}, {"use_depth": 1}],
)
def test_config_validation(kw: dict) -> None:
    with pytest.raises(ValueError):
        FlowNetConfig(**kw)


def test_use_depth_changes_input_channels() -> None:
    rgb, rgbd = _small(), _small(use_depth=True)
    assert rgb.in_channels == 6 and rgbd.in_channels == 8
    assert rgb.stem[0].in_channels == 6 and rgbd.stem[0].in_channels == 8
    assert count_parameters(rgbd) > count_parameters(rgb)
    a, b = _pair()
    d0, d1 = torch.rand(1, 1, H, W), torch.rand(1, 1, H, W)
    out = rgbd(a, b, d0, d1)
    assert not torch.equal(out[0], rgbd(a, b, d0 * 0.5, d1)[0])  # depth is actually used
    assert torch.equal(rgb(a, b)[0], rgb(a, b, d0, d1)[0])  # and ignored without use_depth


def test_gradients_reach_all_parameters() -> None:
    net = _small(use_depth=True)
    a, b = _pair()
    flows, conf = net(a, b, torch.rand(1, 1, H, W), torch.rand(1, 1, H, W), return_confidence=True)
    (sum(f.square().mean() for f in flows) + conf.mean()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name


def test_overfits_constant_shift() -> None:
    """rgb1 is rgb0 shifted by (3, -2) px: the net learns that flow on one pair (L1 drops > 10x)."""
    torch.manual_seed(0)
    net = FlowNet(FlowNetConfig(base_channels=8, levels=3))
    g = torch.Generator().manual_seed(1)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 3, H + 16, W + 16, generator=g), 3, 1, 1)
    dx, dy = 3, -2
    rgb0 = base[..., 8 : 8 + H, 8 : 8 + W]
    rgb1 = base[..., 8 - dy : 8 - dy + H, 8 - dx : 8 - dx + W]  # rgb1(p) = rgb0(p - d): flow = d
    target = torch.tensor([float(dx), float(dy)]).view(1, 2, 1, 1)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)

    def loss_fn() -> torch.Tensor:
        return sum(((f - target / 2**k).abs().mean() * 2**k for k, f in enumerate(net(rgb0, rgb1))), torch.tensor(0.0))

    with torch.no_grad():
        first = float((net(rgb0, rgb1)[0] - target).abs().mean())
    for _ in range(200):
        opt.zero_grad()
        loss_fn().backward()
        opt.step()
    with torch.no_grad():
        last = float((net(rgb0, rgb1)[0] - target).abs().mean())
    assert last < first / 10.0, (first, last)


def test_deterministic_with_seed() -> None:
    a, b = _pair()
    n1, n2 = _small(), _small()
    for p1, p2 in zip(n1.parameters(), n2.parameters(), strict=True):
        assert torch.equal(p1, p2)
    assert all(torch.equal(f1, f2) for f1, f2 in zip(n1(a, b), n2(a, b), strict=True))


def test_pad_to_multiple() -> None:
    x = torch.rand(1, 3, 60, 80)
    y = pad_to_multiple(x, 16)
    assert y.shape == (1, 3, 64, 80)
    assert torch.equal(y[..., :60, :], x)
    assert pad_to_multiple(y, 16) is y
    with pytest.raises(ValueError):
        pad_to_multiple(x[0], 16)
