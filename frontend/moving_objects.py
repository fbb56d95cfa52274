"""Moving objects in the flow front ends: which samples the estimate leaves out, the refit around movers that were
missed, and carrying a reference mask to the current frame.

A proposal is a (h, w) bool mask of pixels of the reference frame that may move on their own (e.g. CeMNet^2's
dynamic layer, or the previous pair's mask carried along its flow). `gate_moving_objects` keeps the parts of the
proposals that the geometry says move (`cemslam.frontend.dynamic_gate`) and drops their samples; `background_fit`
refits on the farther samples when nearer ones still disagree with the fit; `mask_matters` tells whether leaving the
kept mask out moves the estimate at all, `mask_moves` whether its pixels move on their own; `warp_mask_forward`
carries the kept mask to the current frame. Poses are ``T_cur_ref`` (4, 4) unless named ``T_ref_cur``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np

from cemslam.frontend.dynamic_gate import DynamicGateConfig, GateResult, depth_disagrees, gate_dynamic_mask
from cemslam.frontend.flow_stage import FlowSamples, flow_irls, flow_residual
from cemslam.frontend.frames import MoverPull, Odometry, PreparedFrame
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.frontend.photometric_refinement import photometric_misfit
from cemslam.geometry.lie import se3_inv, se3_log

__all__ = ["MIN_OWN_MOTION_SAMPLES", "GatedSamples", "background_fit", "carried_mask", "gate_dynamic", "gate_moving_objects",
           "mask_matters", "mask_moves", "warp_mask_forward"]


MIN_OWN_MOTION_SAMPLES = 30
"""`mask_moves` fits a mask's own motion (6 DoF) and takes a median misfit from at least this many samples."""


class GatedSamples(NamedTuple):
    """What `gate_moving_objects` leaves to the estimate."""

    gate: GateResult
    """The gate's result: the kept mask (h, w) bool on the reference frame and the proposed and kept fractions."""
    samples: FlowSamples
    """The samples off the kept mask."""
    T_cur_ref: np.ndarray
    """(4, 4) the fit of the samples no proposal takes (the estimate's start), or the given start when none."""
    movers_depth_m: float
    """Median depth of the samples the kept mask takes out, metres (inf: none)."""


def gate_dynamic(config: OdometryConfig, proposals: list[np.ndarray], samples: FlowSamples, T: np.ndarray,
                 intrinsics: np.ndarray) -> tuple[GateResult, np.ndarray]:
    """Fit the camera motion to the samples no proposal takes (`flow_irls` from ``T``), then keep each proposal's
    regions that move against it (`gate_dynamic_mask`).

    With ``config.dynamic.evidence`` off, or when the proposals leave fewer than ``min_points`` static samples, the
    proposals stand as they are (the area prior still applies).

    Args:
        proposals: (h, w) bool masks on the reference frame; T: (4, 4) ``T_cur_ref`` to start from;
        intrinsics: (4,) ``fx, fy, cx, cy``, pixels.

    Returns:
        The gate's result and the static fit ``T_cur_ref`` (``T`` when there is none).
    """
    us, vs, P, u_obs, v_obs, Zcur = samples
    static = ~np.logical_or.reduce(proposals)[vs, us]
    if config.dynamic.evidence and int(static.sum()) >= config.min_points:
        T, *_ = flow_irls(config, P[static], u_obs[static], v_obs[static], Zcur[static], T, intrinsics)
        res, z1 = flow_residual(P, u_obs, v_obs, T, intrinsics)
        return gate_dynamic_mask(proposals, us, vs, res, depth_disagrees(z1, Zcur, config.dynamic), config.dynamic), T
    # No test (or nothing to test against): the proposals stand as they are, the area prior still applies.
    return gate_dynamic_mask(proposals, us, vs, None, None, config.dynamic), T


def carried_mask(config: OdometryConfig, ref: PreparedFrame) -> np.ndarray | None:
    """``ref.dynamic_mask`` ((h, w) bool: the previous pair's mask carried along its flow, or a keyframe's) when the
    gate takes it as a proposal (``config.dynamic.carry``, the frame's size); None otherwise."""
    mask = ref.dynamic_mask
    return mask if config.dynamic.carry and mask is not None and mask.shape == ref.gray.shape else None


def gate_moving_objects(config: OdometryConfig, ref: PreparedFrame, samples: FlowSamples, dynamic_mask: np.ndarray,
                        T_cur_ref: np.ndarray) -> GatedSamples:
    """Gate the proposals of a pair and drop the samples of what the gate keeps.

    The proposals are ``dynamic_mask`` and, with ``config.dynamic.carry``, ``ref.dynamic_mask`` (the previous pair's
    mask carried along its flow, or a keyframe's) when it has the frame's size.

    Args:
        ref: the reference frame; samples: its `FlowSamples`; dynamic_mask: (h, w) bool proposal on ``ref``;
        T_cur_ref: (4, 4) start of the static fit.
    """
    proposals = [dynamic_mask.astype(bool)]
    carried = carried_mask(config, ref)
    if carried is not None:
        proposals.append(carried)
    gate, T_start = gate_dynamic(config, proposals, samples, T_cur_ref, ref.intrinsics)
    static = ~gate.mask[samples.vs, samples.us]
    movers_depth_m = float("inf")
    if not static.all():
        movers_depth_m = float(np.median(samples.P[~static, 2]))
    return GatedSamples(gate, samples.take(static), T_start, movers_depth_m)


def background_fit(config: OdometryConfig, samples: FlowSamples, odo: Odometry, movers_depth_m: float,
                   intrinsics: np.ndarray, fit: Callable[[FlowSamples], Odometry]) -> Odometry:
    """``odo``, or the fit of the farther samples when the nearer ones move on their own.

    Moving objects pass in front of the static background. When the gate kept a mask in front of what is left
    (``movers_depth_m`` below the median depth left) and the fit of what is left (``odo``) still leaves an rms
    flow residual above ``far_rms_px``, what is left may hold more of the movers (a person the network missed,
    close to the camera). The samples deeper than ``far_quantile`` of the depths left are fitted again; the refit
    replaces ``odo`` (with ``quality.background_fit`` set) when it succeeds and the nearer samples disagree with it
    (median flow residual ``far_near_ratio`` times theirs under ``odo``). Movers the gate finds behind the rest say
    nothing about the depth of those it missed, and a refit on the deeper samples would follow them: no refit then.

    Args:
        config: its ``dynamic`` settings apply; samples: what is left after the gate (`GatedSamples.samples`);
        odo: their fit; movers_depth_m: median depth of the samples the gate kept out, metres;
        intrinsics: (4,) ``fx, fy, cx, cy``, pixels; fit: the estimate of a subset of the samples (as made ``odo``).
    """
    cfg = config.dynamic
    P = samples.P
    if not odo.quality.rms_residual_px > cfg.far_rms_px or not movers_depth_m < float(np.median(P[:, 2])):
        return odo
    far = P[:, 2] >= np.quantile(P[:, 2], cfg.far_quantile)
    if far.all():  # (one depth: nothing nearer to test the refit on)
        return odo
    refit = fit(samples.take(far))
    if not refit.quality.ok:
        return odo
    near = ~far
    u_obs, v_obs = samples.u_obs[near], samples.v_obs[near]

    def near_residual(T_ref_cur: np.ndarray) -> float:
        res, _ = flow_residual(P[near], u_obs, v_obs, se3_inv(T_ref_cur), intrinsics)
        return float(np.median(np.hypot(res[:, 0], res[:, 1])))

    if near_residual(refit.T_ref_cur) <= cfg.far_near_ratio * near_residual(odo.T_ref_cur):
        return odo
    refit.quality.background_fit = True
    return refit


def mask_matters(without: Odometry, whole: Odometry, pull: MoverPull | None, config: DynamicGateConfig
                 ) -> tuple[bool, float, MoverPull | None]:
    """Whether leaving a mask's samples out moves the estimate: by ``min_shift_sigma`` standard deviations or more.

    The shift ``d`` is the twist from the estimate without the masked samples (``without``) to the estimate of all
    samples (``whole``), weighed by the former's covariance ``C`` (Mahalanobis distance). It is tested alone and
    together with the shifts of the earlier pairs the mask was carried through (``pull``): their information-weighted
    mean, as if the mask pulled every estimate the same way, weighed by its own covariance (with ``g = sum C_k^-1
    d_k`` and ``L = sum C_k^-1``, each earlier pair's terms times ``shift_decay`` per pair: ``sqrt(g^T L^-1 g)``). A
    mover far from the camera, or a small one, pulls each estimate by less than its uncertainty but the same way pair
    after pair; static structure taken for a mover pulls as much one way as the other. Weighing by information keeps a
    pair whose estimate is uncertain (a mover filling the view) from hiding the pull the certain ones measured.

    Args:
        without, whole: the two estimates of one pair (``T_ref_cur`` and ``cov_v_omega`` ``[v, omega]``).
        pull: the pull carried to the reference frame with its mask (None: none).
        config: ``min_shift_sigma`` and ``shift_decay``.

    Returns:
        ``(matters, sigma, pull)``: the decision, the larger of the two distances (standard deviations), and the
        pull summed up to this pair (to carry on with the mask). A covariance that cannot be inverted weighs nothing:
        the mask stands (``sigma`` inf) and ``pull`` goes on as it came.
    """
    d = se3_log(se3_inv(without.T_ref_cur) @ whole.T_ref_cur)
    try:
        information = np.linalg.inv(without.cov_v_omega)
    except np.linalg.LinAlgError:
        information = np.full((6, 6), np.nan)
    if not np.all(np.isfinite(information)) or not np.all(np.isfinite(d)):
        return True, float("inf"), pull  # (nothing to weigh the shift by: the mask stands, as without the test)
    this_pair = MoverPull(information @ d, information)
    summed = this_pair
    if pull is not None:
        k = config.shift_decay
        summed = MoverPull(k * pull.information_shift + this_pair.information_shift,
                           k * pull.information + this_pair.information)

    def distance(p: MoverPull) -> float:  # sqrt(g^T L^-1 g): d^T C^-1 d for one pair
        g = p.information_shift
        return float(np.sqrt(max(float(g @ np.linalg.solve(p.information, g)), 0.0)))

    sigma = max(distance(this_pair), distance(summed))
    return sigma >= config.min_shift_sigma, sigma, summed


def mask_moves(config: OdometryConfig, ref: PreparedFrame, cur: PreparedFrame, masked: FlowSamples,
               T_cur_ref: np.ndarray, T_whole: np.ndarray | None = None) -> tuple[bool, float]:
    """Whether the masked samples move on their own: the camera motion explains their pixels photometrically worse
    than a rigid motion of their own, by more than ``config.dynamic.min_own_motion_gain``.

    The camera motion is the estimate without the mask (``T_cur_ref``) or, where it explains the pixels better, the
    one with it (``T_whole``): when the mask covers much of the view, what is left fits the camera motion poorly
    (blur, little texture), and against that estimate alone the mask's own motion, fitted to more samples, would
    win for a static mask too.

    Their own motion is the flow stage's robust fit of their flow alone, started from the camera motion, without its
    depth check (a mover's depth disagrees with the camera's prediction everywhere). The two are compared on the
    images, not on the flow: where a static object's flow went wrong (occlusion boundaries, blur) its own motion
    follows the wrong flow and the camera's explains the intensities better; a mover's own motion explains them
    better.

    Args:
        ref, cur: the pair's frames (from `RgbdOdometry.prepare`); masked: the samples of the kept mask;
        T_cur_ref: (4, 4) the camera motion (the estimate without the mask); T_whole: (4, 4) the estimate of all
            samples, mask included (None: ``T_cur_ref`` alone).

    Returns:
        ``(moves, gain)``: the decision and the misfit under the camera motion over that under their own. Fewer than
        `MIN_OWN_MOTION_SAMPLES` samples, or a misfit that cannot be measured: the mask stands (``gain`` nan).
    """
    if masked.us.size < MIN_OWN_MOTION_SAMPLES:
        return True, float("nan")
    P, us, vs = masked.P, masked.us, masked.vs
    T_own, *_ = flow_irls(config, P, masked.u_obs, masked.v_obs, np.zeros_like(masked.Zcur), T_cur_ref,
                          ref.intrinsics)
    camera = photometric_misfit(ref, cur, P, us, vs, T_cur_ref, config.border_px)
    if T_whole is not None:
        camera = min(camera, photometric_misfit(ref, cur, P, us, vs, T_whole, config.border_px))
    own = photometric_misfit(ref, cur, P, us, vs, T_own, config.border_px)
    if not (np.isfinite(camera) and np.isfinite(own) and own > 0):
        return True, float("nan")
    gain = camera / own
    return gain > config.dynamic.min_own_motion_gain, gain


def warp_mask_forward(mask: np.ndarray, flow: np.ndarray, close_px: int = 5) -> np.ndarray:
    """Carry a mask of the reference frame to the current frame along the flow (forward splat).

    Every masked pixel ``p`` marks the current-frame pixel nearest to ``p + flow(p)``; a morphological
    closing (``close_px`` square) fills the holes that the splat leaves where the region stretches.

    Args:
        mask: (h, w) bool on the reference frame.
        flow: (h, w, 2) pixels, reference to current.
        close_px: closing kernel size, pixels (0: none).

    Returns:
        (h, w) bool on the current frame.
    """
    h, w = mask.shape
    if flow.shape != (h, w, 2):
        raise ValueError(f"flow must be ({h}, {w}, 2), got {flow.shape}")
    vs, us = np.nonzero(mask)
    out = np.zeros((h, w), np.uint8)
    if us.size:
        u1 = np.rint(us + flow[vs, us, 0]).astype(np.int64)
        v1 = np.rint(vs + flow[vs, us, 1]).astype(np.int64)
        ok = (u1 >= 0) & (u1 < w) & (v1 >= 0) & (v1 < h)
        out[v1[ok], u1[ok]] = 1
    if close_px > 1:
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, np.ones((close_px, close_px), np.uint8))
    return out > 0
