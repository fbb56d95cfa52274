"""Moving objects: the gate step, the refit around missed movers, and carrying a mask along the flow."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cemslam.frontend.dynamic_gate import DynamicGateConfig
from cemslam.frontend.flow_stage import FlowSamples, flow_samples
from cemslam.frontend.frame_preparation import prepare_working_frame
from cemslam.frontend.frames import MoverPull, Odometry, PreparedFrame, TrackingQuality
from cemslam.frontend.moving_objects import (
    MIN_OWN_MOTION_SAMPLES,
    background_fit,
    gate_moving_objects,
    mask_matters,
    mask_moves,
    warp_mask_forward,
)
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.geometry.lie import se3_exp

K = np.array([100.0, 100.0, 39.5, 29.5])


def _pair(h: int = 60, w: int = 80) -> tuple[PreparedFrame, PreparedFrame, np.ndarray]:
    """Two frames of a tilted plane and a zero flow (no motion)."""
    v, u = np.mgrid[0:h, 0:w]
    depth = (1.5 + 0.01 * u + 0.004 * v).astype(np.float32)
    gray = np.zeros((h, w), np.uint8)
    return prepare_working_frame(gray, depth, K), prepare_working_frame(gray, depth, K), np.zeros((h, w, 2), np.float32)


def test_warp_mask_forward_moves_the_mask_along_the_flow() -> None:
    mask = np.zeros((40, 50), bool)
    mask[10:20, 10:20] = True
    flow = np.zeros((40, 50, 2), np.float32)
    flow[..., 0], flow[..., 1] = 5.0, -3.0
    out = warp_mask_forward(mask, flow)
    expected = np.zeros_like(mask)
    expected[7:17, 15:25] = True
    assert np.array_equal(out, expected)
    with pytest.raises(ValueError, match="flow"):
        warp_mask_forward(mask, flow[:10])


def test_without_evidence_the_proposal_stands_and_its_samples_leave() -> None:
    cfg = OdometryConfig(pixel_stride=2, border_px=2)
    cfg = dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, evidence=False))
    ref, cur, flow = _pair()
    samples = flow_samples(cfg, ref, cur, flow)
    proposal = np.zeros(flow.shape[:2], bool)
    proposal[:, :40] = True  # the nearer half of the plane
    T0 = np.eye(4)
    gated = gate_moving_objects(cfg, ref, samples, proposal, T0)
    np.testing.assert_array_equal(gated.gate.mask, proposal)
    assert gated.T_cur_ref is T0  # (no static fit without evidence)
    assert np.all(gated.samples.us >= 40) and gated.samples.us.size == int((samples.us >= 40).sum())
    np.testing.assert_allclose(gated.movers_depth_m, np.median(samples.P[samples.us < 40, 2]))
    assert 0 < gated.gate.kept_fraction == gated.gate.proposed_fraction < 1


def test_the_carried_mask_of_the_reference_is_a_second_proposal() -> None:
    cfg = OdometryConfig(pixel_stride=2, border_px=2)
    cfg = dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, evidence=False))
    ref, cur, flow = _pair()
    samples = flow_samples(cfg, ref, cur, flow)
    left, right = np.zeros(flow.shape[:2], bool), np.zeros(flow.shape[:2], bool)
    left[:, :20], right[:, 60:] = True, True
    ref.dynamic_mask = right
    np.testing.assert_array_equal(gate_moving_objects(cfg, ref, samples, left, np.eye(4)).gate.mask, left | right)
    no_carry = dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, carry=False))
    np.testing.assert_array_equal(gate_moving_objects(no_carry, ref, samples, left, np.eye(4)).gate.mask, left)


def _ok(rms_px: float, T_ref_cur: np.ndarray | None = None) -> Odometry:
    return Odometry(np.eye(4) if T_ref_cur is None else T_ref_cur, np.eye(6),
                    TrackingQuality(n_points=100, rms_residual_px=rms_px, ok=True))


def test_no_refit_below_the_rms_threshold_or_with_the_movers_behind() -> None:
    cfg = OdometryConfig(pixel_stride=2, border_px=2)
    ref, cur, flow = _pair()
    samples = flow_samples(cfg, ref, cur, flow)

    def fit(subset: FlowSamples) -> Odometry:
        raise AssertionError("no refit expected")

    low = _ok(0.5 * cfg.dynamic.far_rms_px)
    assert background_fit(cfg, samples, low, 0.1, K, fit) is low
    high = _ok(2.0 * cfg.dynamic.far_rms_px)
    assert background_fit(cfg, samples, high, 100.0, K, fit) is high  # movers behind the rest


def test_the_refit_of_the_far_samples_replaces_the_fit_when_the_near_ones_disagree_with_it() -> None:
    """The nearer samples follow the first fit and not the refit: they move on their own, the refit stays."""
    cfg = OdometryConfig(pixel_stride=2, border_px=2)
    ref, cur, flow = _pair()
    samples = flow_samples(cfg, ref, cur, flow)  # zero flow: the identity explains every sample
    fitted: list[FlowSamples] = []
    off = np.eye(4)
    off[0, 3] = 0.05  # 5 cm sideways: several pixels of flow residual on every sample

    def fit(subset: FlowSamples) -> Odometry:
        fitted.append(subset)
        return _ok(0.1, off)

    first = _ok(2.0 * cfg.dynamic.far_rms_px)
    out = background_fit(cfg, samples, first, 0.1, K, fit)
    assert out is not first and out.quality.background_fit
    (far,) = fitted
    assert 0 < far.us.size < samples.us.size
    assert far.P[:, 2].min() >= np.quantile(samples.P[:, 2], cfg.dynamic.far_quantile)
    same = _ok(2.0 * cfg.dynamic.far_rms_px, off)  # the near samples disagree with both fits alike: the first stays
    assert background_fit(cfg, samples, same, 0.1, K, fit) is same
    assert not same.quality.background_fit


_COV = np.diag([4e-6, 1e-6, 9e-6, 1e-6, 4e-6, 1e-6])
"""(6, 6) ``[v, omega]`` covariance of the estimate without the mask: standard deviations 2, 1, 3 mm, 1, 2, 1 mrad."""


def _estimates(shift: np.ndarray) -> tuple[Odometry, Odometry]:
    """An estimate without the masked samples (identity, `_COV`) and one of all samples ``shift`` (6,) away."""
    without = Odometry(np.eye(4), _COV.copy(), TrackingQuality(ok=True))
    return without, Odometry(se3_exp(shift), _COV.copy(), TrackingQuality(ok=True))


@pytest.mark.parametrize(("sigmas", "matters"), [(0.5, False), (0.99, False), (1.01, True), (3.0, True)])
def test_a_mask_matters_when_leaving_it_out_moves_the_estimate_by_a_standard_deviation(sigmas: float, matters: bool
                                                                                        ) -> None:
    config = DynamicGateConfig(min_shift_sigma=1.0)
    for axis in (0, 2, 4):  # (in units of each axis's own standard deviation: the covariance weighs the shift)
        shift = np.zeros(6)
        shift[axis] = sigmas * np.sqrt(_COV[axis, axis])
        decided, sigma, pull = mask_matters(*_estimates(shift), None, config)
        assert decided is matters
        assert sigma == pytest.approx(sigmas, rel=1e-6)
        np.testing.assert_allclose(pull.information, np.linalg.inv(_COV), rtol=1e-12)
        np.testing.assert_allclose(pull.information_shift, np.linalg.solve(_COV, shift), rtol=1e-12)


def test_a_small_pull_the_same_way_every_pair_adds_up() -> None:
    """0.45 standard deviations per pair, carried without decay: 0.45 sqrt(n) after n pairs, so it matters from the
    fifth pair on; the same pull alternating in sign never does, and with decay 0 each pair stands alone."""
    half = np.zeros(6)
    half[1] = 0.45 * np.sqrt(_COV[1, 1])
    steady, alternating, alone = DynamicGateConfig(shift_decay=1.0), DynamicGateConfig(shift_decay=1.0), \
        DynamicGateConfig(shift_decay=0.0)
    pulls: list[MoverPull | None] = [None, None, None]
    for n in range(1, 9):
        decided, sigma, pulls[0] = mask_matters(*_estimates(half), pulls[0], steady)
        assert sigma == pytest.approx(0.45 * np.sqrt(n), rel=1e-6) and decided is (n >= 5)
        decided, sigma, pulls[1] = mask_matters(*_estimates(half * (-1) ** n), pulls[1], alternating)
        assert not decided and sigma == pytest.approx(0.45, rel=1e-6)
        decided, sigma, pulls[2] = mask_matters(*_estimates(half), pulls[2], alone)
        assert not decided and sigma == pytest.approx(0.45, rel=1e-6)


def test_a_covariance_that_cannot_be_inverted_leaves_the_mask_standing() -> None:
    without, whole = _estimates(np.full(6, 1e-3))
    without.cov_v_omega = np.zeros((6, 6))
    pull = MoverPull(np.ones(6), np.eye(6))
    decided, sigma, carried = mask_matters(without, whole, pull, DynamicGateConfig())
    assert decided and sigma == float("inf") and carried is pull


def _textured(h: int = 60, w: int = 80, shift_px: int = 0) -> tuple[PreparedFrame, PreparedFrame, np.ndarray]:
    """A still camera over a textured tilted plane; the patch ``u`` in [20, 40) of the reference moves ``shift_px``
    to the right in the current frame (the texture, not the depth). Returns the frames and the patch mask."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    depth = (1.5 + 0.01 * u + 0.004 * v).astype(np.float32)

    def texture(uu: np.ndarray) -> np.ndarray:
        return 128 + 60 * np.sin(2 * np.pi * uu / 11.0) * np.cos(2 * np.pi * v / 13.0)

    ref_gray = texture(u)
    cur_gray = ref_gray.copy()
    moved = (u >= 20) & (u < 40 + shift_px)
    cur_gray[moved] = texture(u - shift_px)[moved]
    patch = (u >= 20) & (u < 40)
    frames = [prepare_working_frame(np.clip(g, 0, 255).astype(np.uint8), depth, K) for g in (ref_gray, cur_gray)]
    return frames[0], frames[1], patch


def _patch_samples(cfg: OdometryConfig, ref: PreparedFrame, cur: PreparedFrame, patch: np.ndarray,
                   patch_flow_px: float) -> FlowSamples:
    flow = np.zeros((*patch.shape, 2), np.float32)
    flow[patch, 0] = patch_flow_px
    samples = flow_samples(cfg, ref, cur, flow)
    return samples.take(patch[samples.vs, samples.us])


def test_a_patch_that_moves_explains_its_pixels_better_by_its_own_motion() -> None:
    cfg = OdometryConfig(pixel_stride=1, border_px=2, min_points=50)
    ref, cur, patch = _textured(shift_px=3)
    masked = _patch_samples(cfg, ref, cur, patch, 3.0)
    moves, gain = mask_moves(cfg, ref, cur, masked, np.eye(4))
    assert moves and gain > 3.0
    # The threshold decides: asked for twice that gain, the patch does not move.
    high = dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, min_own_motion_gain=2 * gain))
    assert not mask_moves(high, ref, cur, masked, np.eye(4))[0]


def test_static_structure_with_wrong_flow_is_explained_better_by_the_camera() -> None:
    # Nothing moves, but the flow says the patch moved 3 px (flow gone wrong at an occlusion boundary, say): its
    # own motion follows the wrong flow and leaves the larger photometric misfit.
    cfg = OdometryConfig(pixel_stride=1, border_px=2, min_points=50)
    ref, cur, patch = _textured(shift_px=0)
    moves, gain = mask_moves(cfg, ref, cur, _patch_samples(cfg, ref, cur, patch, 3.0), np.eye(4))
    assert not moves and gain < 0.5


def test_the_camera_motion_is_the_better_of_the_estimates_without_and_with_the_mask() -> None:
    # A static patch with the right (zero) flow; the estimate without the mask is 2 px off (as when too little is
    # left to fit the camera motion to). Against it alone the patch's own motion explains the patch better; against
    # the estimate with the mask (right here) it does not.
    cfg = OdometryConfig(pixel_stride=1, border_px=2, min_points=50)
    ref, cur, patch = _textured(shift_px=0)
    noise = np.random.default_rng(3).normal(0.0, 2.0, cur.gray.shape)  # (so that no misfit is zero)
    cur = prepare_working_frame(np.clip(cur.gray + noise, 0, 255).astype(np.uint8), cur.depth_m, K)
    masked = _patch_samples(cfg, ref, cur, patch, 0.0)
    off = se3_exp(np.array([0.034, 0.0, 0.0, 0.0, 0.0, 0.0]))
    moves, gain = mask_moves(cfg, ref, cur, masked, off)
    assert moves and gain > 2.0
    moves, gain = mask_moves(cfg, ref, cur, masked, off, np.eye(4))
    assert not moves and gain <= 1.0 + 1e-6


def test_too_few_masked_samples_leave_the_mask_standing() -> None:
    cfg = OdometryConfig(pixel_stride=1, border_px=2, min_points=50)
    ref, cur, patch = _textured(shift_px=0)
    masked = _patch_samples(cfg, ref, cur, patch, 3.0)
    few = masked.take(np.arange(masked.us.size) < MIN_OWN_MOTION_SAMPLES - 1)
    moves, gain = mask_moves(cfg, ref, cur, few, np.eye(4))
    assert moves and np.isnan(gain)
