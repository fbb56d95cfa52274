"""Two-frame RGB-D odometry: dense flow -> robust motion-field WLS -> iterative rigid refinement.

The continuous motion field is first order, so one ``MF†`` fit leaves a second-order error. The
refinement is Gauss-Newton on the exact rigid reprojection: warp the reference points with the current
estimate (exact SE(3) with depth), take the residual between the observed flow target and the warped
pixel, and fit a twist to it with ``MF†`` at the warped points (``Q`` there is exactly the Jacobian of the
projection under a left perturbation, see `cemslam.frontend.motion_field`). The first iteration from the
identity is the paper's ``MF†(rho, U, w)``. Weights are IRLS (Huber or Cauchy), masked by depth validity,
image borders and, optionally, agreement with the current frame's depth.

The settings are `cemslam.frontend.odometry_config.OdometryConfig`, the records (`PreparedFrame`, `Odometry`,
`TrackingQuality`) live in `cemslam.frontend.frames` and the working resolution in `cemslam.geometry.resolution`;
all are importable from here too.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np

from cemslam.frontend.dynamic_gate import GateResult, depth_disagrees, gate_dynamic_mask
from cemslam.frontend.edge_covariance import (
    grid_neighbours,
    inverse_equilibrated,
    solve_equilibrated,
    twist_covariance,
)
from cemslam.frontend.flow_classical import ClassicalFlow
from cemslam.frontend.frames import Odometry, PreparedFrame, TrackingQuality
from cemslam.frontend.motion_field_np import motion_field_rows_np
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.frontend.photometric_refinement import refine_photometric, robust_weights
from cemslam.geometry.lie import se3_exp, se3_inv
from cemslam.geometry.resolution import downsample_depth, shrink, working_factor, working_resolution

__all__ = ["FlowFn", "Odometry", "OdometryConfig", "PreparedFrame", "RgbdOdometry", "TrackingQuality",
           "downsample_depth", "make_flow", "shrink", "warp_mask_forward", "working_factor", "working_resolution"]

log = logging.getLogger(__name__)


def _sobel(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) float32 -> ``(d/du, d/dv)``, each (h, w) float32: the smoothed central-difference (Sobel) gradient."""
    return cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)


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


_FAIL_COV = np.diag([1.0, 1.0, 1.0, 0.3, 0.3, 0.3]) ** 2
"""Covariance reported with a failed estimate ([v, omega]: 1 m, 0.3 rad): the graph all but ignores it."""

FlowFn = Callable[[PreparedFrame, PreparedFrame], np.ndarray]
"""A flow source: ``(ref, cur) -> (h, w, 2) float32`` pixels at working resolution."""


def make_flow(config: OdometryConfig) -> FlowFn:
    """A new flow source of ``config.method`` (one per thread: they hold per-instance buffers)."""
    if config.method == "cemnet2":
        from cemslam.frontend.flow_learned import LearnedFlowSeg

        seg_net = LearnedFlowSeg(config.checkpoint or None)
        dis_seg = ClassicalFlow(config.flow) if config.cemnet2_flow == "classical" else None

        def learned_seg(ref: PreparedFrame, cur: PreparedFrame) -> tuple[np.ndarray, np.ndarray]:
            if ref.rgb is None or cur.rgb is None:
                raise ValueError("learned flow needs PreparedFrame.rgb (made by RgbdOdometry.prepare)")
            flow, dyn = seg_net(ref.rgb, cur.rgb, ref.depth_m, ref.intrinsics)
            if dis_seg is not None:  # Net_SEG's layers on Net_OF's flow; the estimate (and the gate) on DIS flow
                flow = dis_seg(ref.gray, cur.gray)
            return flow, dyn

        return learned_seg  # type: ignore[return-value]  (flow plus Net_SEG's dynamic mask of the reference frame)
    if config.method == "cemnet":
        from cemslam.frontend.flow_learned import LearnedFlow

        net = LearnedFlow(config.checkpoint or None)

        def learned(ref: PreparedFrame, cur: PreparedFrame) -> np.ndarray:
            if ref.rgb is None or cur.rgb is None:
                raise ValueError("learned flow needs PreparedFrame.rgb (made by RgbdOdometry.prepare)")
            return net(ref.rgb, cur.rgb)

        return learned
    dis = ClassicalFlow(config.flow)
    return lambda ref, cur: dis(ref.gray, cur.gray)




class FlowSamples(NamedTuple):
    """The flow stage's samples (`RgbdOdometry._flow_samples`), one entry per sample each."""

    us: np.ndarray
    """(N,) int reference pixel column."""
    vs: np.ndarray
    """(N,) int reference pixel row."""
    P: np.ndarray
    """(N, 3) reference points, metres (camera frame of the reference)."""
    u_obs: np.ndarray
    """(N,) float flow target column in the current frame, pixels."""
    v_obs: np.ndarray
    """(N,) float flow target row, pixels."""
    Zcur: np.ndarray
    """(N,) current depth at the flow target, metres (0: none)."""

    def take(self, keep: np.ndarray) -> FlowSamples:
        """The samples where ``keep`` ((N,) bool) is True."""
        return FlowSamples(*(a[keep] for a in self))


class RgbdOdometry:
    """The classical front end: `prepare` each frame once, then `track` any pair of prepared frames.

    A `cemslam.frontend.protocol.FrontEnd`.
    """

    uses_flow = True
    """`track` computes dense flow of ``config.method`` (`make_flow`)."""

    def __init__(self, config: OdometryConfig | None = None) -> None:
        self.config = config or OdometryConfig()
        self.flow = make_flow(self.config)

    def prepare(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                timestamp_s: float = 0.0, depth_timestamp_s: float | None = None) -> PreparedFrame:
        """Convert a full-resolution frame to the working resolution (`working_resolution`, `shrink`).

        ``rgb`` is (H, W, 3) uint8 RGB, or (h, w, 3) already at the working size (decoded smaller), ``depth_m``
        (H, W) float32 metres (0 = invalid) and ``intrinsics`` (4,) ``fx, fy, cx, cy`` of the full-resolution
        image, pixels; ``timestamp_s`` the colour and ``depth_timestamp_s`` the depth capture time, seconds (None:
        captured with the colour).
        """
        depth, Ks, f = working_resolution(rgb, depth_m, intrinsics, self.config.max_width)
        gray = shrink(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), f, depth.shape)  # (as they are when already that size)
        rgb_small = shrink(rgb, f, depth.shape)
        return self.prepare_working(gray, depth, Ks, index, timestamp_s, rgb_small, depth_timestamp_s)

    def prepare_working(self, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                        timestamp_s: float = 0.0, rgb: np.ndarray | None = None,
                        depth_timestamp_s: float | None = None) -> PreparedFrame:
        """A `PreparedFrame` from images already at working resolution (e.g. a stored keyframe).

        Args:
            gray: (h, w) uint8; depth_m: (h, w) float32 metres (0 = invalid); intrinsics: (4,) at that size.
        """
        if gray.ndim != 2 or gray.dtype != np.uint8 or depth_m.shape != gray.shape:
            raise ValueError(f"need (h, w) uint8 gray and depth of the same size, got {gray.shape} {gray.dtype}, "
                             f"{depth_m.shape}")
        depth = depth_m.astype(np.float32, copy=False)
        gray_f32 = gray.astype(np.float32)
        gu, gv = _sobel(gray_f32)
        du, dv = _sobel(depth)
        # Depth gradients are only trusted where the whole 3x3 neighbourhood is valid and smooth.
        valid = cv2.erode((depth > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        valid &= np.maximum(np.abs(du), np.abs(dv)) < 0.05 * np.maximum(depth, 0.1)
        valid_f = valid.astype(np.float32)
        # cv2.merge interleaves channels several times faster than np.dstack.
        interp = cv2.merge([gray_f32, gu, gv, depth])
        interp_depth = cv2.merge([du, dv, valid_f, np.zeros_like(valid_f)])
        return PreparedFrame(gray, depth, np.asarray(intrinsics, dtype=np.float64), index, timestamp_s, rgb, gray_f32,
                             interp[..., 1:3], interp, interp_depth, depth_timestamp_s=depth_timestamp_s)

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
                ``dynamic_mask`` is that mask carried to ``cur`` along the flow (`warp_mask_forward`).
        """
        h, w = ref.gray.shape
        if flow.shape != (h, w, 2):
            raise ValueError(f"flow must be ({h}, {w}, 2), got {flow.shape}")
        if dynamic_mask is not None and dynamic_mask.shape != (h, w):
            raise ValueError(f"dynamic_mask must be ({h}, {w}), got {dynamic_mask.shape}")
        T_init = np.eye(4) if T_ref_cur_init is None else np.asarray(T_ref_cur_init, dtype=np.float64)
        if T_init.shape != (4, 4):
            raise ValueError(f"T_ref_cur_init must be (4, 4), got {T_init.shape}")
        samples = self._flow_samples(ref, cur, flow)
        T_start = se3_inv(T_init)  # T_cur_ref: the scene motion in the camera frame
        gate = None
        movers_depth_m = float("inf")  # median depth of the samples the gate keeps out
        if dynamic_mask is not None:
            proposals = [dynamic_mask.astype(bool)]
            carried = ref.dynamic_mask
            if self.config.dynamic.carry and carried is not None and carried.shape == (h, w):
                proposals.append(carried)  # the previous pair's mask carried along its flow (or a keyframe's)
            gate, T_start = self._gate_dynamic(proposals, samples, T_start, ref.intrinsics)
            dynamic_mask = gate.mask
            us, vs = samples.us, samples.vs
            static = ~dynamic_mask[vs, us]
            if not static.all():
                movers_depth_m = float(np.median(samples.P[~static, 2]))
            samples = samples.take(static)
        odo = self._track_with_flow(ref, cur, samples, T_init, T_start)
        if gate is not None and gate.kept_fraction > 0 and odo.quality.ok:
            odo = self._background_fit(ref, cur, samples, T_init, T_start, odo, movers_depth_m)
        if gate is not None:
            odo.quality.dynamic_proposed = gate.proposed_fraction
            odo.quality.dynamic_kept = gate.kept_fraction
        if dynamic_mask is not None:
            odo.reference_dynamic_mask = dynamic_mask
            odo.dynamic_mask = warp_mask_forward(dynamic_mask, flow)
        return odo

    def _background_fit(self, ref: PreparedFrame, cur: PreparedFrame, samples: FlowSamples,
                        T_init: np.ndarray, T_start: np.ndarray, odo: Odometry, movers_depth_m: float) -> Odometry:
        """``odo``, or the fit of the farther samples when the nearer ones move on their own.

        Moving objects pass in front of the static background. When the gate kept a mask in front of what is left
        (``movers_depth_m`` below the median depth left) and the fit of what is left (``odo``) still leaves an rms
        flow residual above ``far_rms_px``, what is left may hold more of the movers (a person the network missed,
        close to the camera). The samples deeper than ``far_quantile`` of the depths left are fitted again; the refit
        replaces ``odo`` when it succeeds and the nearer samples disagree with it (median flow residual
        ``far_near_ratio`` times theirs under ``odo``). Movers the gate finds behind the rest say nothing about the
        depth of those it missed, and a refit on the deeper samples would follow them: no refit then.

        Args:
            samples: what is left after the gate (`_flow_samples`); T_init, T_start: as for `_track_with_flow`;
            movers_depth_m: median depth of the samples the gate kept out, metres.
        """
        cfg = self.config.dynamic
        P = samples.P
        if not odo.quality.rms_residual_px > cfg.far_rms_px or not movers_depth_m < float(np.median(P[:, 2])):
            return odo
        far = P[:, 2] >= np.quantile(P[:, 2], cfg.far_quantile)
        if far.all():  # (one depth: nothing nearer to test the refit on)
            return odo
        refit = self._track_with_flow(ref, cur, samples.take(far), T_init, T_start)
        if not refit.quality.ok:
            return odo
        near = ~far
        u_obs, v_obs = samples.u_obs[near], samples.v_obs[near]

        def near_residual(T_ref_cur: np.ndarray) -> float:
            res, _ = self._flow_residual(P[near], u_obs, v_obs, se3_inv(T_ref_cur), ref.intrinsics)
            return float(np.median(np.hypot(res[:, 0], res[:, 1])))

        if near_residual(refit.T_ref_cur) <= cfg.far_near_ratio * near_residual(odo.T_ref_cur):
            return odo
        refit.quality.background_fit = True
        return refit

    def _flow_samples(self, ref: PreparedFrame, cur: PreparedFrame, flow: np.ndarray
                      ) -> FlowSamples:
        """The flow stage's samples: pixels with a usable depth whose flow stays inside the image.

        Returns:
            ``(us, vs)`` (N,) int reference pixels, ``P`` (N, 3) their points (metres), ``(u_obs, v_obs)`` (N,) their
            flow targets (pixels) and ``Zcur`` (N,) the current depth there (metres, 0: none).
        """
        h, w = ref.gray.shape
        fx, fy, cx, cy = ref.intrinsics
        b = self.config.border_px
        us, vs, Z = self._sample_points(ref)
        fl = flow[vs, us].astype(np.float64)
        u_obs, v_obs = us + fl[:, 0], vs + fl[:, 1]
        keep = (u_obs >= b) & (u_obs <= w - 1 - b) & (v_obs >= b) & (v_obs <= h - 1 - b)
        us, vs, Z, u_obs, v_obs = us[keep], vs[keep], Z[keep], u_obs[keep], v_obs[keep]
        P = np.stack([(us - cx) * Z / fx, (vs - cy) * Z / fy, Z], axis=1)
        Zcur = cur.depth_m[np.rint(v_obs).astype(np.int64), np.rint(u_obs).astype(np.int64)].astype(np.float64)
        return FlowSamples(us, vs, P, u_obs, v_obs, Zcur)

    def _gate_dynamic(self, proposals: list[np.ndarray], samples: FlowSamples, T: np.ndarray,
                      intrinsics: np.ndarray) -> tuple[GateResult, np.ndarray]:
        """Fit the camera motion to the samples no proposal takes, then keep each proposal's regions that move
        against it (`gate_dynamic_mask`). When the proposals leave fewer than ``min_points`` static samples, they stand
        as they are (the area prior still applies). Returns the gate's result and the static fit ``T_cur_ref`` (the
        initial guess of the final fit; ``T`` when there is none)."""
        cfg = self.config
        us, vs, P, u_obs, v_obs, Zcur = samples
        static = ~np.logical_or.reduce(proposals)[vs, us]
        if cfg.dynamic.evidence and int(static.sum()) >= cfg.min_points:
            T, *_ = self._flow_irls(P[static], u_obs[static], v_obs[static], Zcur[static], T, intrinsics)
            res, z1 = self._flow_residual(P, u_obs, v_obs, T, intrinsics)
            return gate_dynamic_mask(proposals, us, vs, res, depth_disagrees(z1, Zcur, cfg.dynamic), cfg.dynamic), T
        # No test (or nothing to test against): the proposals stand as they are, the area prior still applies.
        return gate_dynamic_mask(proposals, us, vs, None, None, cfg.dynamic), T

    @staticmethod
    def _flow_residual(P: np.ndarray, u_obs: np.ndarray, v_obs: np.ndarray, T: np.ndarray, intrinsics: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        """``(flow target - projection of T @ P`` (N, 2) pixels, depth of ``T @ P`` (N,) metres)``."""
        fx, fy, cx, cy = intrinsics
        P1 = P @ T[:3, :3].T + T[:3, 3]
        z1 = np.where(P1[:, 2] > 1e-3, P1[:, 2], 1e-3)
        return np.stack([u_obs - (fx * P1[:, 0] / z1 + cx), v_obs - (fy * P1[:, 1] / z1 + cy)], axis=1), z1

    def _track_with_flow(self, ref: PreparedFrame, cur: PreparedFrame, samples: FlowSamples,
                         T_init: np.ndarray, T_start: np.ndarray) -> Odometry:
        """The flow stage from ``T_start`` (``T_cur_ref``) on ``samples`` (`_flow_samples`), then the refinement.
        A failed estimate returns ``T_init`` (``T_ref_cur``)."""
        cfg = self.config
        us, vs, P, u_obs, v_obs, Zcur = samples
        fx, fy, cx, cy = ref.intrinsics
        n = us.size
        if n < cfg.min_points:
            q = TrackingQuality(n_points=n, reason=f"only {n} points with valid depth and flow")
            return Odometry(T_init, _FAIL_COV.copy(), q)
        obs = np.stack([u_obs, v_obs], axis=1)
        T, w_all, H, it, converged = self._flow_irls(P, u_obs, v_obs, Zcur, T_start, ref.intrinsics)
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
            return Odometry(T_init, _FAIL_COV.copy(), q)
        if inlier_ratio < cfg.min_inlier_ratio:
            q.reason = f"inlier ratio {inlier_ratio:.2f} < {cfg.min_inlier_ratio}"
            return Odometry(se3_inv(T), _FAIL_COV.copy(), q)
        q.ok = True
        if cfg.photometric_iterations > 0:
            if cfg.refine_flow_inliers:
                sel = (err < 3 * cfg.robust_k_px) & (w_all > 0)
                if int(sel.sum()) >= cfg.min_points:
                    P, us, vs = P[sel], us[sel], vs[sel]
            refined = refine_photometric(self.config, ref, cur, P, us, vs, T)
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

    def _flow_irls(self, P: np.ndarray, u_obs: np.ndarray, v_obs: np.ndarray, Zcur: np.ndarray, T: np.ndarray,
                   intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:
        """Robust Gauss-Newton of the exact rigid reprojection on the flow targets (the flow stage).

        Args:
            P: (N, 3) reference points, metres; u_obs, v_obs: (N,) their flow targets in the current frame, pixels;
            Zcur: (N,) the current depth at the targets, metres (0: none); T: (4, 4) initial ``T_cur_ref``;
            intrinsics: (4,) ``fx, fy, cx, cy``, pixels.

        Returns:
            ``(T_cur_ref, IRLS weights (N,), normal matrix (6, 6), iterations, converged)``.
        """
        cfg = self.config
        fx, fy, cx, cy = intrinsics
        converged = False
        it = 0
        H = np.eye(6)
        w_all = np.zeros(P.shape[0])
        Pt = np.ascontiguousarray(P.T)  # (3, N): small matrix products are much faster this way round
        obs_u, obs_v = u_obs - cx, v_obs - cy
        Qt, Qw = np.empty((2, 6, P.shape[0])), np.empty((2, 6, P.shape[0]))  # (written in place each iteration)
        for it in range(1, cfg.max_iterations + 1):  # noqa: B007 (used after the loop)
            P1 = T[:3, :3] @ Pt + T[:3, 3:4]
            z1 = P1[2]
            front = z1 > 1e-3
            rho = 1.0 / np.where(front, z1, 1.0)
            x1, y1 = fx * P1[0] * rho, fy * P1[1] * rho
            ru, rv = obs_u - x1, obs_v - y1
            err = np.sqrt(ru * ru + rv * rv)
            w_all = robust_weights(err, cfg.robust, cfg.robust_k_px) * front
            if cfg.depth_check:
                bad = (Zcur > 0) & (np.abs(Zcur - z1) > cfg.depth_check_abs_m + cfg.depth_check_rel * z1)
                w_all = np.where(bad, 0.0, w_all)
            motion_field_rows_np(x1, y1, rho, fx, fy, out=Qt)
            np.multiply(Qt, w_all, out=Qw)
            H = Qw[0] @ Qt[0].T + Qw[1] @ Qt[1].T
            if float(w_all.sum()) < 6:
                break
            delta = solve_equilibrated(H, Qw[0] @ ru + Qw[1] @ rv)
            T = se3_exp(delta) @ T
            if float(np.sqrt(delta @ delta)) < cfg.tol:
                converged = True
                break
        return T, w_all, H, it, converged

    def _sample_points(self, ref: PreparedFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels ``(us, vs)`` (N,) int on the ``pixel_stride`` grid inside the border with a usable depth
        ``Z`` (N,) float64 metres."""
        cfg = self.config
        h, w = ref.gray.shape
        st, b = cfg.pixel_stride, cfg.border_px
        vs, us = np.mgrid[b: h - b: st, b: w - b: st]
        us, vs = us.ravel(), vs.ravel()
        Z = ref.depth_m[vs, us].astype(np.float64)
        keep = (Z > cfg.depth_min_m) & (Z < cfg.depth_max_m)
        return us[keep], vs[keep], Z[keep]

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
        us, vs, P, neighbours = self._reference_points(ref)
        if us.size < cfg.min_points:
            return Odometry(T_init, _FAIL_COV.copy(), TrackingQuality(n_points=int(us.size), reason="too few valid depths"))
        refined = refine_photometric(self.config, ref, cur, P, us, vs, se3_inv(T_init), max(cfg.photometric_iterations, 1),
                                           neighbours)
        if refined is None:
            q = TrackingQuality(n_points=int(us.size), reason="too few points in view")
            return Odometry(T_init, _FAIL_COV.copy(), q)
        T, H, n_it, inside = refined
        q = TrackingQuality(n_points=int(us.size), inlier_ratio=inside, iterations=n_it, converged=True,
                            ok=inside >= cfg.min_inlier_ratio)
        if not q.ok:
            q.reason = f"only {inside:.2f} of the points stay in view"
            return Odometry(T_init, _FAIL_COV.copy(), q)
        return Odometry(se3_inv(T), self._covariance_from_information(H), q)

    def _reference_points(self, ref: PreparedFrame
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """`_sample_points` of ``ref`` as ``(us, vs, P (N, 3) metres, grid neighbours or None)``, kept in
        ``ref.cache``: a keyframe's are the same for every frame tracked against it (read-only)."""
        cfg = self.config
        measured = cfg.covariance == "measured"  # (only the measured covariance needs the neighbours)
        key = ("reference_points", cfg.pixel_stride, cfg.border_px, cfg.depth_min_m, cfg.depth_max_m, measured)
        hit = ref.cache.get(key)
        if hit is None:
            fx, fy, cx, cy = ref.intrinsics
            us, vs, Z = self._sample_points(ref)
            P = np.stack([(us - cx) * Z / fx, (vs - cy) * Z / fy, Z], axis=1)
            neighbours = grid_neighbours(us, vs, cfg.pixel_stride) if measured and us.size else None
            hit = ref.cache[key] = (us, vs, P, neighbours)
        return hit

