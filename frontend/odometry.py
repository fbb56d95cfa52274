"""Two-frame RGB-D odometry of the flow front ends: dense flow -> robust motion-field fit -> iterative rigid refinement.

`RgbdOdometry` runs the ``classical`` (DIS flow), ``cemnet`` (learned Net_OF flow) and ``cemnet2`` (Net_OF with the
static/dynamic Net_SEG) front ends; the Open3D peers are `cemslam.frontend.odometry_open3d`. It orchestrates:

* `cemslam.frontend.frame_preparation`: each frame at the working resolution (`PreparedFrame`);
* `cemslam.frontend.flow_sources`: the pair's dense flow of ``config.method`` (`make_flow`);
* `cemslam.frontend.flow_stage`: the reference points with their flow targets and the robust fit to them;
* `cemslam.frontend.moving_objects`: the samples of moving objects left out, the refit around missed ones;
* `cemslam.frontend.photometric_refinement`: the final (photometric + depth) refinement, also alone for keyframe
  edges (`RgbdOdometry.refine`).

The continuous motion field is first order, so one ``MF†`` fit leaves a second-order error. The flow stage is
Gauss-Newton on the exact rigid reprojection: warp the reference points with the current estimate (exact SE(3) with
depth), take the residual between the observed flow target and the warped pixel, and fit a twist to it with ``MF†``
at the warped points (``Q`` there is exactly the Jacobian of the projection under a left perturbation, see
`cemslam.frontend.motion_field`). The first iteration from the identity is the paper's ``MF†(rho, U, w)``. Weights
are IRLS (Huber or Cauchy), masked by depth validity, image borders and, optionally, agreement with the current
frame's depth.

The settings are `cemslam.frontend.odometry_config.OdometryConfig`, the records (`PreparedFrame`, `Odometry`,
`TrackingQuality`) live in `cemslam.frontend.frames` and the working resolution in `cemslam.geometry.resolution`;
all are importable from here too, as are `FlowFn`, `make_flow`, `FlowSamples` and `warp_mask_forward`.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from cemslam.frontend.edge_covariance import inverse_equilibrated, twist_covariance
from cemslam.frontend.flow_sources import FlowFn, make_flow
from cemslam.frontend.flow_stage import FlowSamples, backproject, flow_irls, flow_samples, reference_points
from cemslam.frontend.frame_preparation import half_resolution, prepare_frame, prepare_working_frame
from cemslam.frontend.frames import Odometry, PreparedFrame, TrackingQuality
from cemslam.frontend.moving_objects import (
    background_fit,
    carried_mask,
    gate_moving_objects,
    mask_matters,
    mask_moves,
    warp_mask_forward,
)
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.frontend.photometric_refinement import photometric_misfit, refine_photometric
from cemslam.geometry.lie import se3_inv
from cemslam.geometry.resolution import downsample_depth, shrink, working_factor, working_resolution

__all__ = ["FAIL_COV", "FlowFn", "FlowSamples", "Odometry", "OdometryConfig", "PreparedFrame", "RgbdOdometry",
           "TrackingQuality", "downsample_depth", "make_flow", "shrink", "warp_mask_forward", "working_factor",
           "working_resolution"]

log = logging.getLogger(__name__)

FAIL_COV = np.diag([1.0, 1.0, 1.0, 0.3, 0.3, 0.3]) ** 2
"""Covariance reported with a failed estimate ([v, omega]: 1 m, 0.3 rad): the graph all but ignores it."""


class RgbdOdometry:
    """The flow front ends (``classical``, ``cemnet``, ``cemnet2``): `prepare` each frame once, then `track` any pair
    of prepared frames.

    A `cemslam.frontend.protocol.FrontEnd`.
    """

    uses_flow = True
    """`track` computes dense flow of ``config.method`` (`make_flow`)."""

    def __init__(self, config: OdometryConfig | None = None) -> None:
        self.config = config or OdometryConfig()
        self.flow = make_flow(self.config)
        cfg = self.config
        learned = cfg.method == "cemnet" or (cfg.method == "cemnet2" and cfg.cemnet2_flow == "network")
        self._prior_start = cfg.prior_start == "always" or (cfg.prior_start == "learned" and learned)
        self._coarse_config = dataclasses.replace(cfg, border_px=cfg.border_px // 2, covariance="inflated")

    def prepare(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                timestamp_s: float = 0.0, depth_timestamp_s: float | None = None) -> PreparedFrame:
        """Convert a full-resolution frame to the working resolution (`prepare_frame`).

        ``rgb`` is (H, W, 3) uint8 RGB, or (h, w, 3) already at the working size (decoded smaller), ``depth_m``
        (H, W) float32 metres (0 = invalid) and ``intrinsics`` (4,) ``fx, fy, cx, cy`` of the full-resolution
        image, pixels; ``timestamp_s`` the colour and ``depth_timestamp_s`` the depth capture time, seconds (None:
        captured with the colour).
        """
        return prepare_frame(self.config, rgb, depth_m, intrinsics, index, timestamp_s, depth_timestamp_s)

    def prepare_working(self, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                        timestamp_s: float = 0.0, rgb: np.ndarray | None = None,
                        depth_timestamp_s: float | None = None) -> PreparedFrame:
        """A `PreparedFrame` from images already at working resolution, e.g. a stored keyframe
        (`prepare_working_frame`).

        Args:
            gray: (h, w) uint8; depth_m: (h, w) float32 metres (0 = invalid); intrinsics: (4,) at that size.
        """
        return prepare_working_frame(gray, depth_m, intrinsics, index, timestamp_s, rgb, depth_timestamp_s)

    def track(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur_init: np.ndarray | None = None) -> Odometry:
        """Estimate the camera motion from ``ref`` to ``cur``.

        Args:
            ref, cur: prepared frames of one size.
            T_ref_cur_init: (4, 4) initial guess (identity if None), e.g. from a motion model.

        Returns:
            `Odometry` with ``T_ref_cur``, its covariance and a `TrackingQuality` (``ok`` False on failure:
            the pose is then the initial guess with a large covariance).
        """
        if ref.gray.shape != cur.gray.shape:
            raise ValueError(f"frames differ in size: {ref.gray.shape} vs {cur.gray.shape}")
        out = self.flow(ref, cur)
        flow, dynamic = out if isinstance(out, tuple) else (out, None)
        return self.track_with_flow(ref, cur, flow, T_ref_cur_init, dynamic_mask=dynamic)

    def track_with_flow(self, ref: PreparedFrame, cur: PreparedFrame, flow: np.ndarray,
                        T_ref_cur_init: np.ndarray | None = None, dynamic_mask: np.ndarray | None = None) -> Odometry:
        """`track` with a given flow (any flow source).

        Args:
            flow: (h, w, 2) float32 pixels at working resolution, from ``ref`` to ``cur``.
            dynamic_mask: optional (h, w) bool, True on ``ref`` pixels of moving objects (a proposal, e.g. CeMNet^2's
                dynamic layer): with ``config.dynamic.evidence`` only its parts that the geometry says move are kept,
                and the area prior applies either way (`cemslam.frontend.dynamic_gate`); ``ref.dynamic_mask`` (the
                previous pair's, carried) is a second proposal (``config.dynamic.carry``). The kept pixels take no part
                in the estimate (flow stage and refinement); they are the result's ``reference_dynamic_mask``, and its
                ``dynamic_mask`` is that mask carried to ``cur`` along the flow (`warp_mask_forward`). A kept mask that
                does not move the estimate (`mask_matters`, ``config.dynamic.min_shift_sigma``; with the pull carried
                in ``ref.mover_pull``) is dropped, and the estimate is that of all samples.
        """
        h, w = ref.gray.shape
        if flow.shape != (h, w, 2):
            raise ValueError(f"flow must be ({h}, {w}, 2), got {flow.shape}")
        if dynamic_mask is not None and dynamic_mask.shape != (h, w):
            raise ValueError(f"dynamic_mask must be ({h}, {w}), got {dynamic_mask.shape}")
        T_init = np.eye(4) if T_ref_cur_init is None else np.asarray(T_ref_cur_init, dtype=np.float64)
        if T_init.shape != (4, 4):
            raise ValueError(f"T_ref_cur_init must be (4, 4), got {T_init.shape}")
        samples = flow_samples(self.config, ref, cur, flow)
        T_start = se3_inv(T_init)  # T_cur_ref: the scene motion in the camera frame
        if dynamic_mask is None:
            return self._estimate(ref, cur, samples, T_init, T_start)
        every = samples
        gated = gate_moving_objects(self.config, ref, samples, dynamic_mask, T_start)
        gate, samples = gated.gate, gated.samples
        odo = self._estimate(ref, cur, samples, T_init, gated.T_cur_ref)
        mask, kept, pull, sigma, gain = gate.mask, gate.kept_fraction, None, float("nan"), float("nan")
        if kept > 0:
            pull = ref.mover_pull
            if odo.quality.ok:
                odo = background_fit(self.config, samples, odo, gated.movers_depth_m, ref.intrinsics,
                                     lambda subset: self._estimate(ref, cur, subset, T_init, gated.T_cur_ref))
            if odo.quality.ok and self.config.dynamic.min_shift_sigma > 0:
                # Does the mask matter? The estimate of every sample, as without a mask.
                whole = self._estimate(ref, cur, every, T_init, T_start)
                if whole.quality.ok:
                    matters, sigma, pull = mask_matters(odo, whole, pull, self.config.dynamic)
                    dyn = self.config.dynamic
                    held = carried_mask(self.config, ref)
                    carried = held is not None and bool(held.any())
                    if matters and not carried and dyn.min_own_motion_gain > 0 and sigma < dyn.own_motion_max_sigma:
                        # A new mask that pulls the estimate by a few sd: does it move? Its own motion against the
                        # camera's, on the images.
                        matters, gain = mask_moves(self.config, ref, cur, every.take(mask[every.vs, every.us]),
                                                   se3_inv(odo.T_ref_cur), se3_inv(whole.T_ref_cur))
                    if not matters:
                        odo, mask, kept = whole, np.zeros_like(mask), 0.0
                        odo.quality.mover_mask_dropped = True
        odo.quality.dynamic_proposed = gate.proposed_fraction
        odo.quality.dynamic_kept = kept
        odo.quality.mover_shift_sigma = sigma
        odo.quality.mover_motion_gain = gain
        odo.reference_dynamic_mask = mask
        odo.dynamic_mask = warp_mask_forward(mask, flow)
        odo.mover_pull = pull
        return odo

    def _estimate(self, ref: PreparedFrame, cur: PreparedFrame, samples: FlowSamples, T_init: np.ndarray,
                  T_start: np.ndarray) -> Odometry:
        """The flow stage (`flow_irls`) from ``T_start`` (``T_cur_ref``) on ``samples`` (`flow_samples`), then the
        photometric refinement from its result (``photometric_iterations`` > 0) and, with ``prior_start``, from
        ``T_start`` too (the one with the lower `photometric_misfit` is kept).

        A failed estimate (fewer than ``min_points`` samples, a degenerate fit) returns ``T_init`` (``T_ref_cur``)
        with `FAIL_COV`; one with too low an inlier ratio returns the flow stage's pose with `FAIL_COV`.
        """
        cfg = self.config
        us, vs, P, u_obs, v_obs, Zcur = samples
        fx, fy, cx, cy = ref.intrinsics
        n = us.size
        if n < cfg.min_points:
            q = TrackingQuality(n_points=n, reason=f"only {n} points with valid depth and flow")
            return self._rescue(ref, cur, T_start, Odometry(T_init, FAIL_COV.copy(), q))
        obs = np.stack([u_obs, v_obs], axis=1)
        T, w_all, H, it, converged = flow_irls(cfg, P, u_obs, v_obs, Zcur, T_start, ref.intrinsics)
        # Statistics at the final estimate (one more residual evaluation).
        P1 = P @ T[:3, :3].T + T[:3, 3]
        z1 = np.where(P1[:, 2] > 1e-3, P1[:, 2], 1.0)
        r = obs - np.stack([fx * P1[:, 0] / z1 + cx, fy * P1[:, 1] / z1 + cy], axis=1)
        err = np.linalg.norm(r, axis=1)
        wsum = float(w_all.sum())
        Hn = H
        d = 1.0 / np.sqrt(np.maximum(np.diag(Hn), 1e-300))
        cond = float(np.linalg.cond(Hn * d[:, None] * d[None, :])) if wsum >= 6 else float("inf")
        inlier_ratio = float(np.mean((err < 3 * cfg.robust_k_px) & (w_all > 0)))
        q = TrackingQuality(
            n_points=n,
            inlier_ratio=inlier_ratio,
            rms_residual_px=float(np.sqrt(np.sum(w_all * err**2) / max(wsum, 1e-12))),
            condition_number=cond,
            iterations=it,
            converged=converged,
        )
        if wsum < 6 or not np.isfinite(cond) or cond > cfg.max_condition:
            q.reason = f"degenerate geometry (condition number {cond:.3g})"
            return self._rescue(ref, cur, T_start, Odometry(T_init, FAIL_COV.copy(), q))
        if inlier_ratio < cfg.min_inlier_ratio:
            q.reason = f"inlier ratio {inlier_ratio:.2f} < {cfg.min_inlier_ratio}"
            return self._rescue(ref, cur, T_start, Odometry(se3_inv(T), FAIL_COV.copy(), q))
        q.ok = True
        if cfg.photometric_iterations > 0:
            if cfg.refine_flow_inliers:
                sel = (err < 3 * cfg.robust_k_px) & (w_all > 0)
                if int(sel.sum()) >= cfg.min_points:
                    P, us, vs = P[sel], us[sel], vs[sel]
            refined = self._refine(ref, cur, P, us, vs, T)
            if refined is not None and self._prior_start:
                # The flow stage's estimate may lie outside the refinement's basin (aliased or blurred flow); the
                # prediction, refined too, may not: the lower photometric residual decides.
                other = self._refine(ref, cur, P, us, vs, T_start, coarse=True)
                if other is not None and (photometric_misfit(ref, cur, P, us, vs, other[0], cfg.border_px)
                                          < photometric_misfit(ref, cur, P, us, vs, refined[0], cfg.border_px)):
                    refined = other
                    q.from_prior = True
            if refined is not None:
                T, H_ref, n_it, _ = refined
                q.iterations += n_it
                return Odometry(se3_inv(T), self._covariance_from_information(H_ref), q)
            log.debug("photometric refinement skipped (too few points inside the image)")
        cov = twist_covariance(H, float(np.sum(w_all * err**2)), wsum)
        cov = 0.5 * (cov + cov.T) * cfg.cov_inflation
        # The covariance is of the left perturbation of T_cur_ref; for T_ref_cur = inv(T_cur_ref) that is
        # the right perturbation with the opposite sign, so the same matrix.
        return Odometry(se3_inv(T), cov, q)

    def _refine(self, ref: PreparedFrame, cur: PreparedFrame, P: np.ndarray, us: np.ndarray, vs: np.ndarray,
                T: np.ndarray, neighbours: tuple[np.ndarray, np.ndarray] | None = None, coarse: bool = False,
                ) -> tuple[np.ndarray, np.ndarray, int, float] | None:
        """`refine_photometric` of ``T`` (``T_cur_ref``) on the points ``P`` (N, 3) metres at pixels ``us, vs`` (N,);
        with ``coarse`` (a start from the prediction, which may be pixels off) first ``photometric_coarse_iterations``
        on the half-resolution images, on the half-resolution pixels of those points. The flow stage's estimate is
        refined at working resolution only: started that near, the coarse level moves it towards the photometric
        optimum's bias (rolling shutter, blur) rather than into a basin."""
        cfg = self.config
        if cfg.photometric_coarse_iterations > 0 and min(ref.gray.shape) >= 32 and coarse:
            ref_c, cur_c = half_resolution(ref), half_resolution(cur)
            h, w = ref_c.gray.shape
            # Every other point each way: a start for the working resolution needs no more.
            step = 2 * cfg.pixel_stride
            pick = ((us - us.min()) % step == 0) & ((vs - vs.min()) % step == 0)
            us_c, vs_c = (us[pick] // 2).clip(0, w - 1), (vs[pick] // 2).clip(0, h - 1)
            Z = ref_c.depth_m[vs_c, us_c].astype(np.float64)
            good = (Z > cfg.depth_min_m) & (Z < cfg.depth_max_m)
            us_c, vs_c = us_c[good], vs_c[good]
            if us_c.size >= cfg.min_points:
                start = refine_photometric(self._coarse_config, ref_c, cur_c,
                                           backproject(us_c, vs_c, Z[good], ref_c.intrinsics), us_c, vs_c, T,
                                           cfg.photometric_coarse_iterations)
                if start is not None:
                    T = start[0]
        return refine_photometric(cfg, ref, cur, P, us, vs, T, None, neighbours)

    def _rescue(self, ref: PreparedFrame, cur: PreparedFrame, T_start: np.ndarray, failed: Odometry) -> Odometry:
        """A pair whose flow stage failed (``failed``), refined from the initial guess ``T_start`` (``T_cur_ref``)
        alone when ``prior_start`` applies (a learned flow, which fails under strong blur where the images still
        align): kept when enough points stay in view and it leaves a lower `photometric_misfit` than the guess;
        ``failed`` otherwise."""
        cfg = self.config
        if not self._prior_start or cfg.photometric_iterations == 0:
            return failed
        us, vs, P, neighbours = reference_points(cfg, ref)
        if us.size < cfg.min_points:
            return failed
        refined = self._refine(ref, cur, P, us, vs, T_start, neighbours, coarse=True)
        if refined is None or refined[3] < cfg.min_inlier_ratio:
            return failed
        T, H, n_it, inside = refined
        if not (photometric_misfit(ref, cur, P, us, vs, T, cfg.border_px)
                < photometric_misfit(ref, cur, P, us, vs, T_start, cfg.border_px)):
            return failed
        q = failed.quality
        log.debug("flow stage failed (%s); kept the refinement from the initial guess", q.reason)
        q.ok, q.from_prior, q.reason, q.iterations = True, True, "", q.iterations + n_it
        q.inlier_ratio = inside
        return Odometry(se3_inv(T), self._covariance_from_information(H), q)

    def _covariance_from_information(self, H: np.ndarray) -> np.ndarray:
        """``H^-1`` (whitened normal matrix -> covariance), symmetrised, times ``measured_cov_scale`` or ``cov_inflation``
        (``covariance``)."""
        cov = inverse_equilibrated(H)
        cfg = self.config
        return 0.5 * (cov + cov.T) * (cfg.measured_cov_scale if cfg.covariance == "measured" else cfg.cov_inflation)

    def refine(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur_init: np.ndarray) -> Odometry:
        """Only the final (photometric + depth) refinement, from a good initial guess (no flow).

        Used for keyframe-to-frame edges, whose initial guess is the chained frame-to-frame estimate.
        ``quality.ok`` is False (with the initial guess returned) when too few points stay in view.
        """
        cfg = self.config
        T_init = np.asarray(T_ref_cur_init, dtype=np.float64)
        us, vs, P, neighbours = reference_points(cfg, ref)
        if us.size < cfg.min_points:
            return Odometry(T_init, FAIL_COV.copy(), TrackingQuality(n_points=int(us.size), reason="too few valid depths"))
        refined = refine_photometric(self.config, ref, cur, P, us, vs, se3_inv(T_init), max(cfg.photometric_iterations, 1),
                                     neighbours)
        if refined is None:
            q = TrackingQuality(n_points=int(us.size), reason="too few points in view")
            return Odometry(T_init, FAIL_COV.copy(), q)
        T, H, n_it, inside = refined
        q = TrackingQuality(n_points=int(us.size), inlier_ratio=inside, iterations=n_it, converged=True,
                            ok=inside >= cfg.min_inlier_ratio)
        if not q.ok:
            q.reason = f"only {inside:.2f} of the points stay in view"
            return Odometry(T_init, FAIL_COV.copy(), q)
        return Odometry(se3_inv(T), self._covariance_from_information(H), q)
