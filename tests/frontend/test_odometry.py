"""Two-frame odometry on the bundled synthetic sample (exact ground truth)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cemslam.frontend.odometry import OdometryConfig, PreparedFrame, RgbdOdometry
from cemslam.geometry.lie import rotation_angle_deg, se3_exp, se3_inv
from cemslam.geometry.trajectory import read_tum
from cemslam.io.tum import TumSequence


@pytest.fixture(scope="module")
def sample(sample_dir: Path) -> tuple[TumSequence, np.ndarray]:
    seq = TumSequence(sample_dir)
    gt = read_tum(sample_dir / "groundtruth.txt")
    return seq, gt.T_world_cam


def _prepared(odo: RgbdOdometry, seq: TumSequence, i: int) -> PreparedFrame:
    f = seq.frame(i)
    return odo.prepare(f.rgb, f.depth_m, f.intrinsics.as_array(), i, f.timestamp_s)


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    E = se3_inv(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3])


def _exact_flow(ref: PreparedFrame, T_ref_cur: np.ndarray) -> np.ndarray:
    h, w = ref.depth_m.shape
    fx, fy, cx, cy = ref.intrinsics
    v, u = np.mgrid[0:h, 0:w]
    Z = np.where(ref.depth_m > 0, ref.depth_m, 1.0).astype(np.float64)
    P = np.stack([(u - cx) * Z / fx, (v - cy) * Z / fy, Z], -1).reshape(-1, 3)
    T = se3_inv(T_ref_cur)
    P1 = P @ T[:3, :3].T + T[:3, 3]
    flow = np.stack([fx * P1[:, 0] / P1[:, 2] + cx - u.ravel(), fy * P1[:, 1] / P1[:, 2] + cy - v.ravel()], -1)
    return flow.reshape(h, w, 2).astype(np.float32)


@pytest.mark.parametrize(("i", "j"), [(0, 1), (10, 11), (20, 23)])
def test_track_recovers_ground_truth_motion(sample: tuple[TumSequence, np.ndarray], i: int, j: int) -> None:
    seq, T_world_cam = sample
    odo = RgbdOdometry()
    ref, cur = _prepared(odo, seq, i), _prepared(odo, seq, j)
    T_true = se3_inv(T_world_cam[i]) @ T_world_cam[j]
    res = odo.track(ref, cur)
    assert res.quality.ok, res.quality
    dt, dr = _errors(res.T_ref_cur, T_true)
    moved = float(np.linalg.norm(T_true[:3, 3]))
    assert moved > 0.003  # the test is about a real motion
    assert dt < 1e-3 and dr < 0.05, (dt, dr)
    assert res.cov_v_omega.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(res.cov_v_omega) > 0)


def test_exact_flow_without_refinement_is_exact(sample: tuple[TumSequence, np.ndarray]) -> None:
    """The Gauss-Newton iteration on the motion field converges to the exact rigid motion."""
    seq, T_world_cam = sample
    odo = RgbdOdometry(OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30))
    ref, cur = _prepared(odo, seq, 5), _prepared(odo, seq, 9)
    T_true = se3_inv(T_world_cam[5]) @ T_world_cam[9]
    res = odo.track_with_flow(ref, cur, _exact_flow(ref, T_true))
    dt, dr = _errors(res.T_ref_cur, T_true)
    assert dt < 1e-6 and dr < 1e-5, (dt, dr)
    # One MF† step alone (the first-order model) is clearly worse: the refinement matters.
    one = RgbdOdometry(OdometryConfig(photometric_iterations=0, depth_check=False, max_iterations=1))
    dt1, _ = _errors(one.track_with_flow(ref, cur, _exact_flow(ref, T_true)).T_ref_cur, T_true)
    assert dt1 > 100 * dt


def test_refine_converges_from_a_perturbed_guess(sample: tuple[TumSequence, np.ndarray]) -> None:
    seq, T_world_cam = sample
    odo = RgbdOdometry()
    ref, cur = _prepared(odo, seq, 30), _prepared(odo, seq, 36)
    T_true = se3_inv(T_world_cam[30]) @ T_world_cam[36]
    T_init = T_true @ se3_exp(np.array([0.01, -0.008, 0.006, 0.004, -0.003, 0.002]))
    res = odo.refine(ref, cur, T_init)
    assert res.quality.ok
    dt, dr = _errors(res.T_ref_cur, T_true)
    dt0, _ = _errors(T_init, T_true)
    assert dt < 1e-3 and dr < 0.05 and dt < 0.1 * dt0


def test_no_depth_is_flagged_as_failure(sample: tuple[TumSequence, np.ndarray]) -> None:
    seq, _ = sample
    odo = RgbdOdometry()
    f0, f1 = seq.frame(0), seq.frame(1)
    K = f0.intrinsics.as_array()
    ref = odo.prepare(f0.rgb, np.zeros_like(f0.depth_m), K)
    cur = odo.prepare(f1.rgb, f1.depth_m, K)
    guess = se3_exp(np.array([0.01, 0, 0, 0, 0, 0]))
    res = odo.track(ref, cur, guess)
    assert not res.quality.ok
    assert "points" in res.quality.reason
    assert np.allclose(res.T_ref_cur, guess)
    assert np.all(np.diag(res.cov_v_omega) >= 0.09)


def test_bad_inputs_raise_value_error(sample: tuple[TumSequence, np.ndarray]) -> None:
    seq, _ = sample
    odo = RgbdOdometry()
    f = seq.frame(0)
    with pytest.raises(ValueError, match="rgb"):
        odo.prepare(f.rgb[..., 0], f.depth_m, f.intrinsics.as_array())
    with pytest.raises(ValueError, match="depth_m"):
        odo.prepare(f.rgb, f.depth_m[:-1], f.intrinsics.as_array())
    ref = _prepared(odo, seq, 0)
    with pytest.raises(ValueError, match="flow"):
        odo.track_with_flow(ref, ref, np.zeros((3, 3, 2), np.float32))
    with pytest.raises(ValueError):
        OdometryConfig(robust="l3")


def _exact_pair(sample: tuple[TumSequence, np.ndarray], odo: RgbdOdometry
                ) -> tuple[PreparedFrame, PreparedFrame, np.ndarray, np.ndarray]:
    """Frames 5 -> 9 of the sample, their exact flow (h, w, 2) pixels and the true (4, 4) ``T_ref_cur``."""
    seq, T_world_cam = sample
    ref, cur = _prepared(odo, seq, 5), _prepared(odo, seq, 9)
    T_true = se3_inv(T_world_cam[5]) @ T_world_cam[9]
    return ref, cur, _exact_flow(ref, T_true), T_true


def _mover_pair(sample: tuple[TumSequence, np.ndarray], odo: RgbdOdometry
                ) -> tuple[PreparedFrame, PreparedFrame, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frames 5 -> 9 with their exact flow, except in a box that moves on its own (3 px right, 1 px down), and two
    proposed masks: the mover and a static patch that a segmentation network might call dynamic."""
    ref, cur, flow, T_true = _exact_pair(sample, odo)
    h, w = flow.shape[:2]
    mover = np.zeros((h, w), bool)
    mover[h // 4: h // 2, w // 4: w // 2] = True
    flow[mover] += (3.0, 1.0)
    false_static = np.zeros((h, w), bool)
    false_static[h // 2: 3 * h // 4, 5 * w // 8: 7 * w // 8] = True
    return ref, cur, flow, T_true, mover, false_static


def test_a_gated_proposal_keeps_the_mover_out_and_gives_static_structure_back(
        sample: tuple[TumSequence, np.ndarray]) -> None:
    odo = RgbdOdometry(OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30))
    ref, cur, flow, T_true, mover, false_static = _mover_pair(sample, odo)
    biased = odo.track_with_flow(ref, cur, flow)
    assert _errors(biased.T_ref_cur, T_true)[0] > 1e-3  # the mover matters when nothing masks it
    res = odo.track_with_flow(ref, cur, flow, dynamic_mask=mover | false_static)
    dt, dr = _errors(res.T_ref_cur, T_true)
    assert dt < 1e-6 and dr < 1e-5, (dt, dr)
    kept = res.reference_dynamic_mask
    assert kept is not None
    assert kept[mover & (ref.depth_m > 0)].mean() > 0.9  # (cells at the box's border may hold too few samples)
    assert not kept[false_static].any()
    assert 0 < res.quality.dynamic_kept < res.quality.dynamic_proposed
    assert res.dynamic_mask is not None and res.dynamic_mask.shape == kept.shape  # carried to the current frame


def test_without_evidence_the_proposal_stands(sample: tuple[TumSequence, np.ndarray]) -> None:
    cfg = OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30)
    odo = RgbdOdometry(dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, evidence=False)))
    ref, cur, flow, T_true, mover, false_static = _mover_pair(sample, odo)
    res = odo.track_with_flow(ref, cur, flow, dynamic_mask=mover | false_static)
    assert np.array_equal(res.reference_dynamic_mask, mover | false_static)
    assert _errors(res.T_ref_cur, T_true)[0] < 1e-6


def test_the_carried_mask_is_a_second_proposal(sample: tuple[TumSequence, np.ndarray]) -> None:
    """The reference frame's mask (carried from the previous pair) is tested too: the network may miss the mover."""
    odo = RgbdOdometry(OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30))
    ref, cur, flow, T_true, mover, false_static = _mover_pair(sample, odo)
    ref.dynamic_mask = mover
    res = odo.track_with_flow(ref, cur, flow, dynamic_mask=false_static)
    assert _errors(res.T_ref_cur, T_true)[0] < 1e-6
    assert res.reference_dynamic_mask is not None and not res.reference_dynamic_mask[false_static].any()
    no_carry = RgbdOdometry(dataclasses.replace(odo.config, dynamic=dataclasses.replace(odo.config.dynamic, carry=False)))
    assert _errors(no_carry.track_with_flow(ref, cur, flow, dynamic_mask=false_static).T_ref_cur, T_true)[0] > 1e-3


def test_a_kept_mask_that_does_not_move_the_estimate_is_dropped(sample: tuple[TumSequence, np.ndarray]) -> None:
    """``frontend.dynamic.min_shift_sigma``: the gate keeps the mover, and leaving it out moves the estimate by
    ``mover_shift_sigma`` standard deviations. Asked for more, the mask is dropped and the estimate is exactly the one
    without a proposal; a pull carried the same way with the mask makes it stand again. (The box moves in the flow
    only, so the test on the images, ``min_own_motion_gain``, is off here.)"""
    base = OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30)
    cfg = dataclasses.replace(base, dynamic=dataclasses.replace(base.dynamic, min_shift_sigma=1e-9,
                                                                min_own_motion_gain=0.0))
    odo = RgbdOdometry(cfg)
    ref, cur, flow, T_true, mover, _ = _mover_pair(sample, odo)
    rng = np.random.default_rng(0)  # (flow noise, so that the covariance is not ~0)
    flow += rng.normal(0.0, 0.3, size=flow.shape).astype(np.float32)
    kept = odo.track_with_flow(ref, cur, flow, dynamic_mask=mover)
    sigma = kept.quality.mover_shift_sigma
    assert kept.quality.dynamic_kept > 0 and sigma > 0 and kept.mover_pull is not None
    no_mask = odo.track_with_flow(ref, cur, flow)
    strict = dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, min_shift_sigma=2 * sigma, shift_decay=1))
    dropped = RgbdOdometry(strict).track_with_flow(ref, cur, flow, dynamic_mask=mover)
    np.testing.assert_array_equal(dropped.T_ref_cur, no_mask.T_ref_cur)
    assert dropped.quality.dynamic_kept == 0 and dropped.reference_dynamic_mask is not None
    assert dropped.quality.mover_mask_dropped and not kept.quality.mover_mask_dropped
    assert not dropped.reference_dynamic_mask.any() and not dropped.dynamic_mask.any()
    assert dropped.quality.mover_shift_sigma == pytest.approx(sigma)
    assert dropped.mover_pull is not None  # (the pull goes on with the track, dropped or not)
    pull = kept.mover_pull
    ref.dynamic_mask, ref.mover_pull = np.zeros_like(mover), pull._replace(information_shift=3 * pull.information_shift)
    carried = RgbdOdometry(strict).track_with_flow(ref, cur, flow, dynamic_mask=mover)  # 4 shifts, twice the information
    assert carried.quality.dynamic_kept > 0 and carried.quality.mover_shift_sigma == pytest.approx(2 ** 1.5 * sigma)
    np.testing.assert_array_equal(carried.T_ref_cur, kept.T_ref_cur)
    always = dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, min_shift_sigma=0.0))
    untested = RgbdOdometry(always).track_with_flow(ref, cur, flow, dynamic_mask=mover)
    assert np.isnan(untested.quality.mover_shift_sigma) and untested.quality.dynamic_kept > 0
    assert _errors(untested.T_ref_cur, T_true)[0] < _errors(no_mask.T_ref_cur, T_true)[0]


def test_a_new_mask_whose_pixels_the_camera_explains_is_dropped(sample: tuple[TumSequence, np.ndarray]) -> None:
    """``frontend.dynamic.min_own_motion_gain``: the box of `_mover_pair` moves in the flow only; the images say it
    is static (flow gone wrong), so the camera motion explains its pixels better than its own motion does, and its
    mask is dropped: the estimate is the one without a proposal. Asked for less gain than that, or with the test off,
    the mask stands; a mask carried from the pair before, or one that moves the estimate by ``own_motion_max_sigma``
    or more, is not tested."""
    base = OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30)
    cfg = dataclasses.replace(base, dynamic=dataclasses.replace(base.dynamic, min_shift_sigma=1e-9,
                                                                own_motion_max_sigma=1e12))
    odo = RgbdOdometry(cfg)
    ref, cur, flow, _, mover, _ = _mover_pair(sample, odo)
    rng = np.random.default_rng(0)
    flow += rng.normal(0.0, 0.3, size=flow.shape).astype(np.float32)
    dropped = odo.track_with_flow(ref, cur, flow, dynamic_mask=mover)
    gain = dropped.quality.mover_motion_gain
    assert 0 < gain < 0.5 and dropped.quality.mover_mask_dropped and dropped.quality.dynamic_kept == 0
    np.testing.assert_array_equal(dropped.T_ref_cur, odo.track_with_flow(ref, cur, flow).T_ref_cur)

    def with_dynamic(**changes: float) -> RgbdOdometry:
        return RgbdOdometry(dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, **changes)))

    for lenient in (with_dynamic(min_own_motion_gain=gain / 2), with_dynamic(min_own_motion_gain=0.0)):
        stands = lenient.track_with_flow(ref, cur, flow, dynamic_mask=mover)
        assert stands.quality.dynamic_kept > 0 and not stands.quality.mover_mask_dropped
    sigma = with_dynamic(min_own_motion_gain=0.0).track_with_flow(ref, cur, flow, dynamic_mask=mover
                                                                  ).quality.mover_shift_sigma
    untested = with_dynamic(own_motion_max_sigma=sigma / 2).track_with_flow(ref, cur, flow, dynamic_mask=mover)
    assert untested.quality.dynamic_kept > 0 and np.isnan(untested.quality.mover_motion_gain)
    ref.dynamic_mask = np.zeros_like(mover)
    ref.dynamic_mask[0, 0] = True  # (something carried from the pair before)
    carried = odo.track_with_flow(ref, cur, flow, dynamic_mask=mover)
    assert carried.quality.dynamic_kept > 0 and np.isnan(carried.quality.mover_motion_gain)
    # Without ``carry`` the gate ignores the reference's mask, and so does this test: the new mask is tested.
    uncarried = with_dynamic(carry=False).track_with_flow(ref, cur, flow, dynamic_mask=mover)
    assert uncarried.quality.mover_mask_dropped and uncarried.quality.mover_motion_gain == pytest.approx(gain)


def test_a_refinement_from_the_prediction_rescues_a_wrong_flow(sample: tuple[TumSequence, np.ndarray]) -> None:
    """``frontend.prior_start``: a flow 15 px off everywhere (as an aliased flow on periodic texture) puts the flow
    stage's estimate outside the refinement's basin; refined from the pair's prediction too, the lower photometric
    residual picks the right one. ``learned`` does it for the learned flows only, so not for this classical one."""
    errors = {}
    for mode in ("never", "learned", "always"):
        odo = RgbdOdometry(OdometryConfig(prior_start=mode))
        ref, cur, flow, T_true = _exact_pair(sample, odo)
        res = odo.track_with_flow(ref, cur, flow + np.array([15.0, -7.5], np.float32), T_true)
        assert res.quality.ok
        errors[mode] = _errors(res.T_ref_cur, T_true)[0]
        assert res.quality.from_prior is (mode == "always")
    assert errors["never"] > 0.01 and errors["learned"] == errors["never"] and errors["always"] < 5e-4, errors
    good = RgbdOdometry(OdometryConfig(prior_start="always"))
    ref, cur, flow, T_true = _exact_pair(sample, good)
    assert _errors(good.track_with_flow(ref, cur, flow, np.eye(4)).T_ref_cur, T_true)[0] < 1e-3  # (a poor guess, a
    # good flow: the flow's refinement stands)


def _garbage_flow(shape: tuple[int, int]) -> np.ndarray:
    """(h, w, 2) pixels of a flow that has failed: tens of pixels, changing from pixel to pixel."""
    h, w = shape
    flow = np.empty((h, w, 2), np.float32)
    flow[..., 0] = 40 * np.sin(np.arange(w) * 1.7)[None]
    flow[..., 1] = 30 * np.cos(np.arange(h) * 2.3)[:, None]
    return flow


@pytest.mark.parametrize("offset", [0.0, 1000.0])
def test_a_failed_flow_stage_is_refined_from_the_prediction(sample: tuple[TumSequence, np.ndarray],
                                                              offset: float) -> None:
    """A flow that fails outright (too few inliers; every target outside the image) leaves the pair to the
    refinement from its prediction where ``prior_start`` applies; without it the pair fails."""
    guess_error = np.array([0.004, 0.0, 0.0, 0.0, np.radians(1.0), 0.0])
    for mode in ("never", "always"):
        odo = RgbdOdometry(OdometryConfig(prior_start=mode))
        ref, cur, _, T_true = _exact_pair(sample, odo)
        guess = T_true @ se3_exp(guess_error)
        res = odo.track_with_flow(ref, cur, _garbage_flow(ref.gray.shape) + np.float32(offset), guess)
        if mode == "never":
            assert not res.quality.ok and res.quality.reason
            assert np.all(np.diag(res.cov_v_omega) >= 0.09)
        else:
            assert res.quality.ok and res.quality.from_prior, res.quality
            dt, dr = _errors(res.T_ref_cur, T_true)
            assert dt < 1e-3 and dr < 0.05, (dt, dr)
            assert np.all(np.linalg.eigvalsh(res.cov_v_omega) > 0) and np.max(np.diag(res.cov_v_omega)) < 1e-3


def test_the_coarse_level_widens_the_refinements_basin(sample: tuple[TumSequence, np.ndarray]) -> None:
    """``photometric_coarse_iterations``: a prediction 3 degrees off (about 15 px at this size) is outside the
    working-resolution refinement's basin and inside that of half resolution first."""
    errors = {}
    for iterations in (0, 4):
        odo = RgbdOdometry(OdometryConfig(prior_start="always", photometric_coarse_iterations=iterations))
        ref, cur, _, T_true = _exact_pair(sample, odo)
        a = np.radians(3.0)
        guess = T_true @ se3_exp(np.array([0.0, 0.0, 0.0, 0.6 * a, 0.8 * a, 0.0]))
        res = odo.track_with_flow(ref, cur, _garbage_flow(ref.gray.shape), guess)
        assert res.quality.ok and res.quality.from_prior
        errors[iterations] = _errors(res.T_ref_cur, T_true)
    assert errors[0][1] > 0.3 and errors[4][1] < 0.01 and errors[4][0] < 1e-4, errors


def test_a_mover_left_in_front_of_the_background_is_fitted_around(sample: tuple[TumSequence, np.ndarray]) -> None:
    """``frontend.dynamic.far_rms_px``: the gate keeps one mover near the camera, but a second one, the next nearest
    structure, is left in the rest (the network missed it). The rest's rms flow residual gives it away, and the refit
    on the farther samples recovers the camera motion; with the refit off the estimate follows the missed mover.
    (The movers move in the flow only, so the test on the images, ``min_own_motion_gain``, is off.)"""
    base = OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30)
    odo = RgbdOdometry(dataclasses.replace(base, dynamic=dataclasses.replace(base.dynamic, min_own_motion_gain=0.0)))
    ref, cur, flow, T_true = _exact_pair(sample, odo)
    depth = ref.depth_m
    q10, q35 = np.quantile(depth[depth > 0], [0.1, 0.35])
    kept, missed = (depth > 0) & (depth < q10), (depth >= q10) & (depth < q35)
    flow[kept] += (3.0, 1.0)
    clean = odo.track_with_flow(ref, cur, flow, dynamic_mask=kept)
    assert clean.quality.dynamic_kept > 0 and not clean.quality.background_fit  # (one motion left: no refit)
    flow[missed] += (4.0, -3.0)
    off_cfg = dataclasses.replace(odo.config, dynamic=dataclasses.replace(odo.config.dynamic, far_rms_px=float("inf")))
    followed = RgbdOdometry(off_cfg).track_with_flow(ref, cur, flow, dynamic_mask=kept)
    assert not followed.quality.background_fit
    assert followed.quality.rms_residual_px > odo.config.dynamic.far_rms_px
    assert _errors(followed.T_ref_cur, T_true)[0] > 5e-3, _errors(followed.T_ref_cur, T_true)
    res = odo.track_with_flow(ref, cur, flow, dynamic_mask=kept)
    assert res.quality.ok and res.quality.background_fit
    assert _errors(res.T_ref_cur, T_true)[0] < 1e-6, _errors(res.T_ref_cur, T_true)
    no_mask = odo.track_with_flow(ref, cur, flow)  # no moving layer: no refit (a single-layer front end)
    assert not no_mask.quality.background_fit


def test_flow_noise_alone_keeps_the_fit_of_all_samples(sample: tuple[TumSequence, np.ndarray]) -> None:
    """``frontend.dynamic.far_near_ratio``: noisy flow of a single motion leaves the same rms residual as a missed
    mover, but near and far agree with the refit alike, so the fit of all the samples stays. (Under this much noise
    the mover does not matter to the estimate, ``min_shift_sigma``; the mask is made to stand to test the refit.)"""
    cfg = OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30)
    odo = RgbdOdometry(dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, min_shift_sigma=0.0)))
    ref, cur, flow, T_true, mover, _ = _mover_pair(sample, odo)
    rng = np.random.default_rng(1)  # (fixed: with far_near_ratio 1 this refit would be kept)
    static = ~mover
    flow[static] += rng.normal(0.0, 1.0, size=(int(static.sum()), 2)).astype(np.float32)
    res = odo.track_with_flow(ref, cur, flow, dynamic_mask=mover)
    assert res.quality.ok and res.quality.dynamic_kept > 0
    assert res.quality.rms_residual_px > odo.config.dynamic.far_rms_px  # (the refit was tried)
    assert not res.quality.background_fit


def test_no_refit_when_the_movers_found_are_behind_the_rest(sample: tuple[TumSequence, np.ndarray]) -> None:
    """The depth order is only a prior when the movers the gate keeps are in front of what is left: with the kept
    mover and a missed one both at the back of the scene, a refit on the deeper samples would follow the missed one.
    (The mask is made to stand, ``min_shift_sigma`` 0: beside the missed mover it barely moves the estimate.)"""
    cfg = OdometryConfig(photometric_iterations=0, depth_check=False, tol=1e-12, max_iterations=30)
    odo = RgbdOdometry(dataclasses.replace(cfg, dynamic=dataclasses.replace(cfg.dynamic, min_shift_sigma=0.0)))
    ref, cur, flow, T_true = _exact_pair(sample, odo)
    depth = ref.depth_m
    q75, q90 = np.quantile(depth[depth > 0], [0.75, 0.9])
    kept, missed = depth > q90, (depth > q75) & (depth <= q90)
    flow[kept] += (3.0, 1.0)
    flow[missed] += (4.0, -3.0)
    res = odo.track_with_flow(ref, cur, flow, dynamic_mask=kept)
    assert res.quality.dynamic_kept > 0 and res.quality.rms_residual_px > odo.config.dynamic.far_rms_px
    assert not res.quality.background_fit
    assert _errors(res.T_ref_cur, T_true)[0] < 0.01, _errors(res.T_ref_cur, T_true)


def test_refine_reuses_a_references_points_and_a_replaced_frame_does_not(sample: tuple[TumSequence, np.ndarray]
                                                                         ) -> None:
    """The keyframe edge's sample points are kept on the reference frame (the same result from the cache), and
    `dataclasses.replace` (e.g. the static depth of a keyframe) gives a frame with its own."""
    seq, T_world_cam = sample
    odo = RgbdOdometry()
    ref, cur = _prepared(odo, seq, 30), _prepared(odo, seq, 33)
    T_init = se3_inv(T_world_cam[30]) @ T_world_cam[33]
    assert ref.cache == {}
    first = odo.refine(ref, cur, T_init)
    assert len(ref.cache) == 1
    again = odo.refine(ref, cur, T_init)
    np.testing.assert_array_equal(first.T_ref_cur, again.T_ref_cur)
    np.testing.assert_array_equal(first.cov_v_omega, again.cov_v_omega)
    w = ref.depth_m.shape[1]
    halved = dataclasses.replace(ref, depth_m=np.where(np.arange(w) < w // 2, ref.depth_m, 0.0).astype(np.float32))
    assert halved.cache == {}
    odo.refine(halved, cur, T_init)
    (us_full, *_), (us_half, *_) = next(iter(ref.cache.values())), next(iter(halved.cache.values()))
    assert 0 < us_half.size < us_full.size


@pytest.mark.parametrize("k", [1.345, 0.5, 1e-13, 0.0])
def test_huber_weights_are_min_one_k_over_err_to_the_last_bit(k: float) -> None:
    from cemslam.frontend.photometric_refinement import robust_weights as _robust_weights

    rng = np.random.default_rng(3)
    err = np.concatenate([np.abs(rng.standard_normal(2000)) * 3, [0.0, k, np.nextafter(k, 2), 1e-300, np.inf, np.nan]])
    expected = np.where(err <= k, 1.0, k / np.maximum(err, 1e-12))
    got = _robust_weights(err, "huber", k)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, expected)
    assert np.all(got[np.isfinite(err)] <= 1.0)
