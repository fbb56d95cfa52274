"""CeMNet^2: hard Gumbel assignment, the two-layer MF† fit, end-to-end gradients, and the cemnet2 front end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cemslam.frontend import motion_field as mf
from cemslam.frontend.flow_learned import BUNDLED_CEMNET2, LearnedFlowSeg
from cemslam.frontend.flow_net import FlowNetConfig
from cemslam.frontend.segmentation import (
    CeMNet2,
    SegNetConfig,
    gumbel_softmax_st,
    robust_single_fit,
    two_layer_fit,
)

T_STATIC = [0.01, -0.005, 0.02, 0.002, -0.003, 0.001]
T_DYNAMIC = [-0.05, 0.03, 0.0, 0.0, 0.02, 0.0]


def _two_motion_scene(b: int = 2, h: int = 64, w: int = 80, dtype: torch.dtype = torch.float64) -> dict[str, torch.Tensor]:
    """Random depth, a box of pixels moving with T_DYNAMIC, the rest with T_STATIC (exact motion fields)."""
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[70.0, 70.0, 39.5, 31.5]] * b, dtype=dtype)
    inv = 1.0 / (1.5 + torch.rand(b, 1, h, w, generator=g, dtype=dtype))
    mask = torch.zeros(b, 1, h, w, dtype=dtype)
    mask[:, :, 10:40, 20:50] = 1.0
    ts, td = torch.tensor([T_STATIC] * b, dtype=dtype), torch.tensor([T_DYNAMIC] * b, dtype=dtype)
    flow = (1 - mask) * mf.motion_field(inv, ts, K) + mask * mf.motion_field(inv, td, K)
    return {"K": K, "inv": inv, "mask": mask, "flow": flow, "ts": ts, "td": td, "valid": torch.ones_like(mask)}


def test_gumbel_is_one_hot_forward_with_gradients() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 2, 5, 6, requires_grad=True)
    for noise in (True, False):
        y = gumbel_softmax_st(logits, tau=0.7, noise=noise)
        assert torch.equal(y.detach().sum(1), torch.ones(2, 5, 6))
        assert set(torch.unique(y.detach()).tolist()) <= {0.0, 1.0}
        weights = torch.arange(y.numel(), dtype=y.dtype).reshape(y.shape)
        (gr,) = torch.autograd.grad((y * weights).sum(), logits)
        assert torch.isfinite(gr).all() and float(gr.abs().sum()) > 0
    # Without noise the forward pass is the argmax.
    y = gumbel_softmax_st(logits, noise=False)
    assert torch.equal(y.detach().argmax(1), logits.detach().argmax(1))
    with pytest.raises(ValueError, match="tau"):
        gumbel_softmax_st(logits, tau=0.0)


def test_two_layer_fit_recovers_both_motions_with_the_true_mask() -> None:
    s = _two_motion_scene()
    seg = torch.cat([1 - s["mask"], s["mask"]], dim=1)
    # Undamped: exact (float64); with the default ridge: within 0.1% of the twists' size.
    twist_s, twist_d, composite = two_layer_fit(s["inv"], s["flow"], seg, s["valid"], s["K"], damping=0.0)
    assert torch.allclose(twist_s, s["ts"], atol=1e-12) and torch.allclose(twist_d, s["td"], atol=1e-12)
    assert float((composite - s["flow"]).abs().max()) < 1e-10
    twist_s, twist_d, composite = two_layer_fit(s["inv"], s["flow"], seg, s["valid"], s["K"])
    assert torch.allclose(twist_s, s["ts"], atol=5e-5) and torch.allclose(twist_d, s["td"], atol=5e-5)
    assert float((composite - s["flow"]).abs().max()) < 1e-3
    # A single layer cannot explain the flow: its fit is off and leaves a large residual on the object.
    one = torch.cat([torch.ones_like(s["mask"]), torch.zeros_like(s["mask"])], dim=1)
    t1, td0, comp1 = two_layer_fit(s["inv"], s["flow"], one, s["valid"], s["K"])
    assert float((t1 - s["ts"]).abs().max()) > 1e-3
    assert float(td0.abs().max()) == 0.0  # the empty layer's damped fit is the zero twist
    assert float((comp1 - s["flow"]).abs().mean()) > 10 * float((composite - s["flow"]).abs().mean())


def test_robust_single_fit_finds_the_background_and_flags_the_object() -> None:
    s = _two_motion_scene()
    twist, res = robust_single_fit(s["inv"], s["flow"], s["valid"], s["K"])
    assert float((twist - s["ts"]).abs().max()) < 0.05 * float(s["ts"].abs().max())
    r = res.norm(dim=1, keepdim=True)
    m = s["mask"] > 0
    assert float(r[m].median()) > 10 * float(r[~m].median())


def test_the_segmentation_gradient_reaches_the_logits_through_each_layers_fit() -> None:
    """Net_SEG's logits get a gradient through MF† of each layer (not only from the area prior)."""
    torch.manual_seed(0)
    net = CeMNet2(FlowNetConfig(base_channels=4, levels=2), SegNetConfig(base_channels=4, levels=2))
    b, h, w = 2, 32, 40
    out = net(torch.rand(b, 3, h, w), torch.rand(b, 3, h, w), torch.full((b, 1, h, w), 0.5),
              torch.full((b, 1, h, w), 0.5), torch.ones(b, 1, h, w), torch.tensor([[40.0, 40.0, 19.5, 15.5]] * b))
    seg = out["seg"]
    assert seg.shape == (b, 2, h, w) and torch.equal(seg.detach().sum(1), torch.ones(b, h, w))
    logits = out["logits"].detach().requires_grad_(True)
    s = _two_motion_scene(b=1, h=h, w=w, dtype=torch.float32)
    hard = gumbel_softmax_st(logits[:1], noise=False)
    _, _, comp = two_layer_fit(s["inv"], s["flow"], hard, s["valid"], s["K"])
    (g_logits,) = torch.autograd.grad((comp - s["flow"]).abs().mean(), logits)
    assert float(g_logits.abs().sum()) > 0


def _tiny_checkpoint(path: Path, width: int = 64, height: int = 48) -> Path:
    torch.manual_seed(0)
    fcfg, scfg = FlowNetConfig(base_channels=4, levels=2), SegNetConfig(base_channels=4, levels=2)
    net = CeMNet2(fcfg, scfg)
    torch.save({"model": net.state_dict(), "step": 0,
                "config": {"model": "cemnet2", "flownet": dataclasses.asdict(fcfg), "segnet": dataclasses.asdict(scfg),
                           "width": width, "height": height}}, path)
    return path


def test_learned_flow_seg_shapes_and_bad_checkpoints(tmp_path: Path) -> None:
    src = LearnedFlowSeg(_tiny_checkpoint(tmp_path / "c2.pt"))
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    flow, dyn = src(a, a, np.full((120, 160), 2.0, np.float32), np.array([150.0, 150.0, 79.5, 59.5]))
    assert flow.shape == (120, 160, 2) and flow.dtype == np.float32
    assert dyn.shape == (120, 160) and dyn.dtype == bool
    from cemslam.errors import ConfigError

    other = tmp_path / "cemnet.pt"
    torch.save({"model": {}, "config": {"model": "cemnet"}}, other)
    with pytest.raises(ConfigError, match="not a CeMNet\\^2"):
        LearnedFlowSeg(other)
    with pytest.raises(ConfigError, match="not found"):
        LearnedFlowSeg(tmp_path / "missing.pt")


@pytest.mark.skipif(not BUNDLED_CEMNET2.is_file(), reason="no bundled CeMNet^2 checkpoint")
def test_cli_run_cemnet2_on_a_dynamic_sequence(tmp_path: Path) -> None:
    from cemslam.cli import main
    from cemslam.synth import SynthConfig, generate_sequence

    seq = tmp_path / "dyn"
    generate_sequence(seq, SynthConfig(n_frames=8, seed=100, moving_objects=1, moving_object_size_m=(0.3, 0.45),
                                       moving_object_speed_mps=0.25, mean_speed_mps=0.25))
    out = tmp_path / "out"
    assert main(["run", str(seq), "--out", str(out), "-q", "--frontend", "cemnet2", "--set", "output.plot=false"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["frontend"]["name"].startswith("cemnet2")
    assert report["frontend"]["failures"] == 0
    assert report["metrics"]["raw"]["rpe_per_frame"]["trans_m"]["rmse"] < 0.05  # sane, not a benchmark
    assert BUNDLED_CEMNET2.stat().st_size < 3 * 2**20
