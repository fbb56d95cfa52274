"""The evidence gate on proposed moving-object masks: known residuals in, known cells out."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cemslam.frontend.dynamic_gate import DynamicGateConfig, depth_disagrees, gate_dynamic_mask

H, W, STRIDE = 120, 160, 4


def _samples() -> tuple[np.ndarray, np.ndarray]:
    vs, us = np.mgrid[0:H:STRIDE, 0:W:STRIDE]
    return us.ravel(), vs.ravel()


def _box(u0: int, v0: int, u1: int, v1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[v0:v1, u0:u1] = True
    return m


def _scene(seed: int = 0, noise_px: float = 0.3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Samples, their residuals (flow noise everywhere, a coherent 2 px motion in the mover) and two proposals."""
    rng = np.random.default_rng(seed)
    us, vs = _samples()
    residual = rng.normal(0.0, noise_px, (us.size, 2))
    mover = _box(24, 24, 72, 72)  # cell-aligned (24 px cells)
    residual[mover[vs, us]] += (2.0, -1.0)
    false_static = _box(96, 48, 144, 96)
    return us, vs, residual, mover, false_static


def test_the_moving_region_is_kept_and_the_static_false_positive_dropped() -> None:
    us, vs, residual, mover, false_static = _scene()
    res = gate_dynamic_mask([mover | false_static], us, vs, residual, np.zeros(us.size, bool), DynamicGateConfig())
    assert np.array_equal(res.mask, mover)
    assert res.proposed_fraction == pytest.approx(float((mover | false_static)[vs, us].mean()))
    assert res.kept_fraction == pytest.approx(float(mover[vs, us].mean()))
    assert res.cells_kept == 4 and res.cells_tested == 8


@pytest.mark.parametrize("noise_px", [0.1, 1.0, 3.0])
def test_a_static_proposal_is_dropped_whatever_the_flow_noise(noise_px: float) -> None:
    """The test is a ratio against the scatter: large but incoherent flow errors (blur) do not look like motion."""
    us, vs, residual, mover, false_static = _scene(noise_px=noise_px)
    residual[mover[vs, us]] -= (2.0, -1.0)  # nothing moves
    res = gate_dynamic_mask([mover | false_static], us, vs, residual, np.zeros(us.size, bool), DynamicGateConfig())
    assert not res.mask.any() and res.kept_fraction == 0.0


def test_a_coherent_sub_pixel_motion_stands_out_of_low_noise() -> None:
    us, vs, residual, mover, _ = _scene(noise_px=0.05)
    residual[mover[vs, us]] += (-2.0 + 0.5, 1.0)  # the mover now moves by 0.5 px
    res = gate_dynamic_mask([mover], us, vs, residual, np.zeros(us.size, bool), DynamicGateConfig())
    assert np.array_equal(res.mask, mover)


def test_depth_disagreement_alone_marks_a_region_moving() -> None:
    us, vs, residual, mover, _ = _scene()
    residual[mover[vs, us]] -= (2.0, -1.0)  # no flow evidence ...
    z_pred = np.full(us.size, 2.0)
    z_cur = np.where(mover[vs, us], 1.5, 2.0)  # ... but it came 0.5 m closer
    cfg = DynamicGateConfig()
    bad = depth_disagrees(z_pred, z_cur, cfg)
    assert np.array_equal(bad, mover[vs, us])
    assert np.array_equal(gate_dynamic_mask([mover], us, vs, residual, bad, cfg).mask, mover)
    off = dataclasses.replace(cfg, depth_evidence=False)
    assert not gate_dynamic_mask([mover], us, vs, residual, bad, off).mask.any()


def test_no_current_depth_is_no_disagreement() -> None:
    cfg = DynamicGateConfig()
    assert not depth_disagrees(np.array([2.0]), np.array([0.0]), cfg).any()
    # The tolerance grows with depth: abs + rel * depth.
    assert depth_disagrees(np.array([2.0, 2.0]), np.array([2.16, 2.14]), cfg).tolist() == [True, False]


def test_each_proposal_is_tested_on_its_own() -> None:
    """A carried mask that stopped moving is given back without taking the network's moving region with it."""
    us, vs, residual, mover, false_static = _scene()
    res = gate_dynamic_mask([mover, false_static], us, vs, residual, np.zeros(us.size, bool), DynamicGateConfig())
    assert np.array_equal(res.mask, mover)


def test_area_prior_drops_too_small_and_too_large_masks() -> None:
    us, vs, residual, mover, _ = _scene()
    cfg = DynamicGateConfig()
    area = float(mover[vs, us].mean())
    assert gate_dynamic_mask([mover], us, vs, residual, None, dataclasses.replace(cfg, min_area=area + 0.01)).mask.sum() == 0
    assert gate_dynamic_mask([mover], us, vs, residual, None, dataclasses.replace(cfg, max_area=area - 0.01)).mask.sum() == 0
    everything = np.ones((H, W), bool)
    assert not gate_dynamic_mask([everything], us, vs, None, None, cfg).mask.any()  # > max_area: nothing left


def test_without_residuals_the_proposals_stand() -> None:
    us, vs, _, mover, false_static = _scene()
    res = gate_dynamic_mask([mover | false_static], us, vs, None, None, DynamicGateConfig())
    assert np.array_equal(res.mask, mover | false_static)


def test_cells_with_too_few_samples_go_back_to_the_static_layer() -> None:
    us, vs, residual, _, _ = _scene()
    speck = _box(24, 24, 32, 32)  # 4 samples
    residual[speck[vs, us]] += (5.0, 0.0)
    cfg = dataclasses.replace(DynamicGateConfig(), min_area=0.0)
    assert not gate_dynamic_mask([speck], us, vs, residual, np.zeros(us.size, bool), cfg).mask.any()
    small = dataclasses.replace(cfg, min_cell_samples=2)
    assert np.array_equal(gate_dynamic_mask([speck], us, vs, residual, np.zeros(us.size, bool), small).mask, speck)


def test_bad_shapes_raise() -> None:
    us, vs, residual, mover, _ = _scene()
    with pytest.raises(ValueError, match="proposals"):
        gate_dynamic_mask([mover, mover[:-1]], us, vs, residual, None, DynamicGateConfig())
    with pytest.raises(ValueError, match="residual_px"):
        gate_dynamic_mask([mover], us, vs, residual[:-1], np.zeros(us.size, bool), DynamicGateConfig())
    with pytest.raises(ValueError, match="min_residual_ratio"):
        DynamicGateConfig(min_residual_ratio=0.5)
