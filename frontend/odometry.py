"""Two-frame RGB-D odometry: dense flow -> robust motion-field WLS -> iterative rigid refinement.

The continuous motion field is first order, so one ``MF†`` fit leaves a second-order error. The
refinement is Gauss-Newton on the exact rigid reprojection: warp the reference points with the current
estimate (exact SE(3) with depth), take the residual between the observed flow target and the warped
pixel, and fit a twist to it with ``MF†`` at the warped points (``Q`` there is exactly the Jacobian of the
projection under a left perturbation, see `cemslam.frontend.motion_field`). The first iteration from the
identity is the paper's ``MF†(rho, U, w)``. Weights are IRLS (Huber or Cauchy), masked by depth validity,
image borders and, optionally, agreement with the current frame's depth.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated

import cv2
import numpy as np
import torch

from cemslam.frontend import motion_field as mf
from cemslam.frontend.flow_classical import ClassicalFlow, ClassicalFlowConfig
from cemslam.frontend.registry import FLOW_SOURCES
from cemslam.geometry.lie import se3_exp, se3_inv
from cemslam.validation import Choice, Range, validate

log = logging.getLogger(__name__)

_ROBUST = ("huber", "cauchy", "none")


@dataclass
class OdometryConfig:
    """Settings of the two-frame front end."""

    max_width: Annotated[int, Range(ge=32)] = 320
    """Working resolution: images wider than this are shrunk by the integer factor ``round(W / max_width)``
    (640x480 -> 320x240; 320x240 stays as it is)."""
    flow_source: Annotated[str, Choice(*FLOW_SOURCES)] = "classical"
    """Flow of the first stage: ``classical`` (OpenCV DIS), ``cemnet`` (the learned Net_OF) or ``cemnet2``
    (CeMNet^2: Net_OF + the static/dynamic Net_SEG; pixels of the dynamic layer are left out of the
    estimate and reported as `Odometry.dynamic_mask`). ``open3d_legacy`` / ``open3d_tensor`` replace this
    whole front end by Open3D's hybrid RGB-D odometry (the peers of `cemslam bench`, no flow; see
    `cemslam.frontend.odometry_open3d`)."""
    checkpoint: str = ""
    """Checkpoint for ``flow_source = "cemnet"`` / ``"cemnet2"`` (empty: the one bundled with the package)."""
    flow: ClassicalFlowConfig = field(default_factory=ClassicalFlowConfig)
    """Classical flow settings."""
    pixel_stride: Annotated[int, Range(ge=1)] = 4
    """Use every n-th pixel (in x and y) of the working image in the WLS; the fit's cost is proportional to the
    number of points (stride 4: ~4,000 at 320x240). Measured effect: docs/tuning/frontend.md."""
    min_depth_m: Annotated[float, Range(gt=0)] = 0.1
    """Reference depths below this are ignored, metres."""
    max_depth_m: float = 6.0
    """Reference depths above this are ignored, metres."""
    border_px: int = 4
    """Pixels this close to the border (working resolution), or whose flow leaves it, are ignored."""
    robust: Annotated[str, Choice(*_ROBUST)] = "huber"
    """IRLS kernel on the flow residual norm: ``huber`` | ``cauchy`` | ``none``."""
    robust_k_px: Annotated[float, Range(gt=0)] = 1.0
    """Kernel width, pixels at working resolution."""
    max_iterations: Annotated[int, Range(ge=1)] = 15
    """Gauss-Newton iterations at most."""
    tol: float = 1e-4
    """Stop when the update's norm (metres + radians) is below this."""
    depth_check: bool = True
    """Drop points whose warped depth disagrees with the current frame's depth (occlusion, motion)."""
    depth_check_abs_m: float = 0.05
    depth_check_rel: float = 0.05
    """Depth disagreement accepted: ``abs + rel * depth``, metres."""
    min_points: int = 200
    """Fewer usable points than this flags the estimate as failed."""
    min_inlier_ratio: float = 0.3
    """A smaller fraction of points within ``3 robust_k_px`` flags the estimate as failed."""
    max_condition: float = 1e8
    """A larger condition number of the (equilibrated) normal matrix flags the estimate as failed."""
    photometric_iterations: int = 8
    """Final refinement on the residual flow measured by brightness constancy (0: off): after warping
    with the flow-based estimate the remaining flow is sub-pixel, where the optical-flow constraint
    ``grad(I1) . u = -(I1(warp) - I0)`` measures it better than a dense matcher. Each iteration fits a twist
    to that constraint with the same motion-field matrix ``Q``."""
    photometric_huber_k: float = 1.345
    """Huber width on the intensity (and depth) residuals, in robust standard deviations (MAD scale)."""
    depth_term: bool = True
    """Add the current frame's depth to the refinement: residual ``D_cur(warp(x)) - Z_warped(x)`` with the
    same motion-field Jacobian (as in hybrid RGB-D odometry). Each term is whitened by its robust scale."""
    depth_weight: float = 4.0
    """Relative weight of the (whitened) depth term against the photometric one. More weight lowers the
    per-frame noise but adds drift to the frame-to-frame chain. Measured effect: docs/tuning/frontend.md."""
    esm_gradient: bool = False
    """Use the mean of the reference and the warped current gradient (ESM) in the photometric Jacobian."""
    refine_flow_inliers: bool = False
    """Run the photometric/depth refinement on the flow stage's IRLS inliers only (flow residual below
    ``3 robust_k_px`` and passing the depth check) instead of on every point: moving objects, which the flow
    stage flags as outliers, then take no part in the refinement either (see the README's dynamic table)."""
    cov_inflation: Annotated[float, Range(gt=0)] = 3000.0
    """Factor applied to the WLS covariance ``sigma^2 (Q^T W Q)^-1``. Pixel errors are spatially correlated
    and partly systematic (flow bias, RGB/depth misregistration), so the raw value is far too optimistic;
    the default brings real-data edges near calibration, which lets the pose graph's Huber kernel work as
    intended. Measured effect: docs/tuning/frontend.md."""

    def __post_init__(self) -> None:
        validate(self, "frontend")
        if not self.min_depth_m < self.max_depth_m:
            raise ValueError(f"need frontend.min_depth_m < frontend.max_depth_m, got {self.min_depth_m!r} and "
                             f"{self.max_depth_m!r}")


@dataclass
class PreparedFrame:
    """A frame at working resolution, ready to be tracked (made by `RgbdOdometry.prepare`)."""

    gray: np.ndarray
    """(h, w) uint8."""
    depth_m: np.ndarray
    """(h, w) float32 metres, 0 = invalid."""
    intrinsics: np.ndarray
    """(4,) ``fx, fy, cx, cy`` at working resolution, pixels."""
    index: int = -1
    timestamp_s: float = 0.0
    rgb: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 3) uint8 RGB at working resolution (for learned flow)."""
    gray_f32: np.ndarray | None = field(default=None, repr=False)
    """(h, w) float32 grey levels (0-255)."""
    grad: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 2) float32 image gradient (d/du, d/dv), grey levels per pixel."""
    interp: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 4) float32 ``[grey, d/du, d/dv, depth]``: what the refinement samples (OpenCV's remap is many times
    faster on 4 channels than on 6)."""
    interp_depth: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 4) float32 ``[depth d/du, depth d/dv, valid, 0]`` (depth gradient in metres per pixel; valid is 1 where
    the depth and its gradient can be interpolated): the refinement's depth-term lookup."""
    dynamic_mask: np.ndarray | None = field(default=None, repr=False)
    """(h, w) bool, True on pixels of independently moving objects (set by the pipeline from the
    ``cemnet2`` front end); None when unknown."""


@dataclass
class TrackingQuality:
    """Diagnostics of one two-frame estimate."""

    n_points: int = 0
    inlier_ratio: float = 0.0
    rms_residual_px: float = float("nan")
    condition_number: float = float("inf")
    iterations: int = 0
    converged: bool = False
    ok: bool = False
    reason: str = ""


@dataclass
class Odometry:
    """Relative camera motion between a reference and a current frame."""

    T_ref_cur: np.ndarray
    """(4, 4) maps current-camera points into the reference camera."""
    cov_v_omega: np.ndarray
    """(6, 6) covariance of ``delta`` in ``T_true = T_ref_cur @ exp(delta)``, order ``[v, omega]`` (m, rad)."""
    quality: TrackingQuality
    dynamic_mask: np.ndarray | None = None
    """(h, w) bool at working resolution, True on the *current* frame's pixels of independently moving
    objects (``cemnet2``: the dynamic layer of the reference frame carried along the flow); None when the
    flow source does not segment."""


def downsample_depth(depth_m: np.ndarray, factor: int, max_spread_m: float = 0.1) -> np.ndarray:
    """Block-average valid depths over ``factor x factor`` blocks; blocks straddling an edge become invalid.

    Args:
        depth_m: (H, W) metres, 0 = invalid.
        factor: integer block size.
        max_spread_m: blocks whose valid depths span more than this are set to 0.

    Returns:
        (H // factor, W // factor) float32 metres.
    """
    h, w = depth_m.shape[0] // factor, depth_m.shape[1] // factor
    d = np.asarray(depth_m[: h * factor, : w * factor], dtype=np.float32)
    # Element-wise over the factor^2 strided sub-images: much faster than reductions over small axes.
    total = np.zeros((h, w), np.float32)
    count = np.zeros((h, w), np.float32)
    hi = np.zeros((h, w), np.float32)
    lo = np.full((h, w), np.float32(1e6))
    for dv in range(factor):
        for du in range(factor):
            q = d[dv::factor, du::factor]
            valid = q > 0
            total += q
            count += valid
            np.maximum(hi, q, out=hi)
            np.minimum(lo, np.where(valid, q, np.float32(1e6)), out=lo)
    bad = (count <= 0.5 * factor * factor) | (hi - lo > max_spread_m)
    return np.where(bad, np.float32(0.0), total / np.maximum(count, 1.0)).astype(np.float32)


def _sobel(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) float32 -> ``(d/du, d/dv)``, each (h, w) float32: the smoothed central-difference (Sobel) gradient."""
    return cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)



def _robust_scale(r: np.ndarray) -> float:
    """MAD-based standard deviation of residuals ``r`` (from at most ~4000 evenly spaced samples)."""
    r = r[:: max(1, r.size // 4000)]
    k = r.size // 2  # the (upper) median by one partial sort: several times faster than np.median
    med = np.partition(r, k)[k]
    return 1.4826 * float(np.partition(np.abs(r - med), k)[k]) + 1e-9


def _robust_weights(err: np.ndarray, kind: str, k: float) -> np.ndarray:
    """IRLS weights of non-negative residual magnitudes ``err`` for ``kind`` ``"huber"``, ``"cauchy"`` or none."""
    if kind == "huber":
        return np.where(err <= k, 1.0, k / np.maximum(err, 1e-12))
    if kind == "cauchy":
        return 1.0 / (1.0 + (err / k) ** 2)
    return np.ones_like(err)


def _solve_equilibrated(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve ``H x = g`` ((6, 6), (6,)) with Jacobi equilibration (the columns of ``Q`` differ in scale)."""
    d = 1.0 / np.sqrt(np.maximum(np.diag(H), 1e-300))
    return d * np.linalg.solve(H * d[:, None] * d[None, :], d * g)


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
    """A new flow source of ``config.flow_source`` (one per thread: they hold per-instance buffers)."""
    if config.flow_source == "cemnet2":
        from cemslam.frontend.flow_learned import LearnedFlowSeg

        seg_net = LearnedFlowSeg(config.checkpoint or None)

        def learned_seg(ref: PreparedFrame, cur: PreparedFrame) -> tuple[np.ndarray, np.ndarray]:
            if ref.rgb is None or cur.rgb is None:
                raise ValueError("learned flow needs PreparedFrame.rgb (made by RgbdOdometry.prepare)")
            flow, dyn = seg_net(ref.rgb, cur.rgb, ref.depth_m, ref.intrinsics)
            if ref.dynamic_mask is not None and ref.dynamic_mask.shape == dyn.shape:
                dyn = dyn | ref.dynamic_mask  # e.g. a keyframe whose moving pixels have no depth left
            return flow, dyn

        return learned_seg  # type: ignore[return-value]  (flow plus the reference frame's dynamic mask)
    if config.flow_source == "cemnet":
        from cemslam.frontend.flow_learned import LearnedFlow

        net = LearnedFlow(config.checkpoint or None)

        def learned(ref: PreparedFrame, cur: PreparedFrame) -> np.ndarray:
            if ref.rgb is None or cur.rgb is None:
                raise ValueError("learned flow needs PreparedFrame.rgb (made by RgbdOdometry.prepare)")
            return net(ref.rgb, cur.rgb)

        return learned
    dis = ClassicalFlow(config.flow)
    return lambda ref, cur: dis(ref.gray, cur.gray)


def working_factor(width: int, max_width: int) -> int:
    """Integer shrink factor from a ``width``-pixel image to the working resolution (see `working_resolution`);
    the working image is ``width // factor`` pixels wide."""
    return max(1, round(width / max_width))


def working_resolution(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, max_width: int
                       ) -> tuple[np.ndarray, np.ndarray, int]:
    """Check a full-resolution frame and bring its depth and intrinsics to the working resolution.

    Images wider than ``max_width`` are shrunk by the integer factor ``f = round(W / max_width)``.

    Args:
        rgb: (H, W, 3) uint8 RGB.
        depth_m: (H, W) float32 metres, 0 = invalid.
        intrinsics: (4,) ``fx, fy, cx, cy`` of the full-resolution image, pixels.

    Returns:
        ``(depth (h, w) float32 metres, intrinsics (4,) at that size, f)``; shrink images with `shrink`.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth_m.shape != rgb.shape[:2]:
        raise ValueError(f"depth_m must be {rgb.shape[:2]}, got {depth_m.shape}")
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
    if K.shape != (4,):
        raise ValueError(f"intrinsics must be (4,) fx, fy, cx, cy, got {K.shape}")
    f = working_factor(rgb.shape[1], max_width)
    depth = downsample_depth(depth_m, f) if f > 1 else depth_m.astype(np.float32, copy=False)
    h, w = depth.shape
    sx, sy = w / rgb.shape[1], h / rgb.shape[0]
    Ks = np.array([K[0] * sx, K[1] * sy, (K[2] + 0.5) * sx - 0.5, (K[3] + 0.5) * sy - 0.5])
    return depth, Ks, f


def shrink(img: np.ndarray, factor: int, shape: tuple[int, ...]) -> np.ndarray:
    """``img`` (H, W[, C]) area-averaged by ``factor`` to ``shape[:2]`` = (h, w) (unchanged when ``factor`` is 1)."""
    if factor == 1:
        return img
    h, w = shape[:2]
    return cv2.resize(img[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA)


class RgbdOdometry:
    """The classical front end: `prepare` each frame once, then `track` any pair of prepared frames.

    A `cemslam.frontend.protocol.FrontEnd`.
    """

    uses_flow = True
    """`track` computes dense flow of ``config.flow_source`` (`make_flow`)."""

    def __init__(self, config: OdometryConfig | None = None) -> None:
        self.config = config or OdometryConfig()
        self.flow = make_flow(self.config)

    def prepare(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                timestamp_s: float = 0.0) -> PreparedFrame:
        """Convert a full-resolution frame to the working resolution.

        Args:
            rgb: (H, W, 3) uint8 RGB.
            depth_m: (H, W) float32 metres, 0 = invalid.
            intrinsics: (4,) ``fx, fy, cx, cy`` of the full-resolution image, pixels.
        """
        depth, Ks, f = working_resolution(rgb, depth_m, intrinsics, self.config.max_width)
        gray = shrink(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), f, depth.shape)
        rgb_small = shrink(rgb, f, depth.shape)
        return self.prepare_working(gray, depth, Ks, index, timestamp_s, rgb_small)

    def prepare_working(self, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                        timestamp_s: float = 0.0, rgb: np.ndarray | None = None) -> PreparedFrame:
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
                             interp[..., 1:3], interp, interp_depth)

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
            dynamic_mask: optional (h, w) bool, True on ``ref`` pixels of moving objects: they take no part in
                the estimate (flow stage and refinement); the result's ``dynamic_mask`` is this mask carried
                to ``cur`` along the flow (`warp_mask_forward`).
        """
        h, w = ref.gray.shape
        if dynamic_mask is not None and dynamic_mask.shape != (h, w):
            raise ValueError(f"dynamic_mask must be ({h}, {w}), got {dynamic_mask.shape}")
        odo = self._track_with_flow(ref, cur, flow, T_ref_cur_init, dynamic_mask)
        if dynamic_mask is not None:
            odo.dynamic_mask = warp_mask_forward(dynamic_mask.astype(bool), flow)
        return odo

    def _track_with_flow(self, ref: PreparedFrame, cur: PreparedFrame, flow: np.ndarray,
                         T_ref_cur_init: np.ndarray | None, dynamic_mask: np.ndarray | None) -> Odometry:
        cfg = self.config
        h, w = ref.gray.shape
        if flow.shape != (h, w, 2):
            raise ValueError(f"flow must be ({h}, {w}, 2), got {flow.shape}")
        T_init = np.eye(4) if T_ref_cur_init is None else np.asarray(T_ref_cur_init, dtype=np.float64)
        if T_init.shape != (4, 4):
            raise ValueError(f"T_ref_cur_init must be (4, 4), got {T_init.shape}")
        fx, fy, cx, cy = ref.intrinsics
        b = cfg.border_px
        us, vs, Z = self._sample_points(ref)
        if dynamic_mask is not None:
            static = ~dynamic_mask[vs, us].astype(bool)
            us, vs, Z = us[static], vs[static], Z[static]
        fl = flow[vs, us].astype(np.float64)
        u_obs, v_obs = us + fl[:, 0], vs + fl[:, 1]
        keep = (u_obs >= b) & (u_obs <= w - 1 - b) & (v_obs >= b) & (v_obs <= h - 1 - b)
        us, vs, Z, u_obs, v_obs = us[keep], vs[keep], Z[keep], u_obs[keep], v_obs[keep]
        n = us.size
        if n < cfg.min_points:
            q = TrackingQuality(n_points=n, reason=f"only {n} points with valid depth and flow")
            return Odometry(T_init, _FAIL_COV.copy(), q)
        P = np.stack([(us - cx) * Z / fx, (vs - cy) * Z / fy, Z], axis=1)
        obs = np.stack([u_obs, v_obs], axis=1)
        Zcur = cur.depth_m[np.rint(v_obs).astype(np.int64), np.rint(u_obs).astype(np.int64)].astype(np.float64)
        T = se3_inv(T_init)  # T_cur_ref: the scene motion in the camera frame
        converged = False
        it = 0
        H = np.eye(6)
        w_all = np.zeros(n)
        r = np.zeros((n, 2))
        Pt = np.ascontiguousarray(P.T)  # (3, N): small matrix products are much faster this way round
        obs_u, obs_v = u_obs - cx, v_obs - cy
        for it in range(1, cfg.max_iterations + 1):  # noqa: B007 (used after the loop)
            P1 = T[:3, :3] @ Pt + T[:3, 3:4]
            z1 = P1[2]
            front = z1 > 1e-3
            rho = 1.0 / np.where(front, z1, 1.0)
            x1, y1 = fx * P1[0] * rho, fy * P1[1] * rho
            ru, rv = obs_u - x1, obs_v - y1
            err = np.sqrt(ru * ru + rv * rv)
            w_all = _robust_weights(err, cfg.robust, cfg.robust_k_px) * front
            if cfg.depth_check:
                bad = (Zcur > 0) & (np.abs(Zcur - z1) > cfg.depth_check_abs_m + cfg.depth_check_rel * z1)
                w_all = np.where(bad, 0.0, w_all)
            Qt = mf.motion_field_rows_np(x1, y1, rho, fx, fy)
            Qw = Qt * w_all
            H = Qw[0] @ Qt[0].T + Qw[1] @ Qt[1].T
            if float(w_all.sum()) < 6:
                break
            delta = _solve_equilibrated(H, Qw[0] @ ru + Qw[1] @ rv)
            T = se3_exp(delta) @ T
            if float(np.sqrt(delta @ delta)) < cfg.tol:
                converged = True
                break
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
            refined = self._refine_photometric(ref, cur, P, us, vs, T)
            if refined is not None:
                T, H_ref, n_it, _ = refined
                q.iterations += n_it
                return Odometry(se3_inv(T), self._covariance_from_information(H_ref), q)
            log.debug("photometric refinement skipped (too few points inside the image)")
        cov = mf.twist_covariance(
            torch.from_numpy(H[None]), torch.tensor([float(np.sum(w_all * err**2))]),
            torch.tensor([wsum], dtype=torch.float64),
        )[0].numpy()
        cov = 0.5 * (cov + cov.T) * cfg.cov_inflation
        # The covariance is of the left perturbation of T_cur_ref; for T_ref_cur = inv(T_cur_ref) that is
        # the right perturbation with the opposite sign, so the same matrix.
        return Odometry(se3_inv(T), cov, q)

    def _sample_points(self, ref: PreparedFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels ``(us, vs)`` (N,) int on the ``pixel_stride`` grid inside the border with a usable depth
        ``Z`` (N,) float64 metres."""
        cfg = self.config
        h, w = ref.gray.shape
        st, b = cfg.pixel_stride, cfg.border_px
        vs, us = np.mgrid[b: h - b: st, b: w - b: st]
        us, vs = us.ravel(), vs.ravel()
        Z = ref.depth_m[vs, us].astype(np.float64)
        keep = (Z > cfg.min_depth_m) & (Z < cfg.max_depth_m)
        return us[keep], vs[keep], Z[keep]

    def _covariance_from_information(self, H: np.ndarray) -> np.ndarray:
        """``H^-1`` (whitened normal matrix -> covariance), symmetrised and inflated by ``cov_inflation``."""
        d = 1.0 / np.sqrt(np.maximum(np.diag(H), 1e-300))
        cov = d[:, None] * np.linalg.inv(H * d[:, None] * d[None, :]) * d[None, :]
        return 0.5 * (cov + cov.T) * self.config.cov_inflation

    def refine(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur_init: np.ndarray) -> Odometry:
        """Only the final (photometric + depth) refinement, from a good initial guess (no flow).

        Used for keyframe-to-frame edges, whose initial guess is the chained frame-to-frame estimate.
        ``quality.ok`` is False (with the initial guess returned) when too few points stay in view.
        """
        cfg = self.config
        fx, fy, cx, cy = ref.intrinsics
        us, vs, Z = self._sample_points(ref)
        T_init = np.asarray(T_ref_cur_init, dtype=np.float64)
        if us.size < cfg.min_points:
            return Odometry(T_init, _FAIL_COV.copy(), TrackingQuality(n_points=int(us.size), reason="too few valid depths"))
        P = np.stack([(us - cx) * Z / fx, (vs - cy) * Z / fy, Z], axis=1)
        refined = self._refine_photometric(ref, cur, P, us, vs, se3_inv(T_init), max(cfg.photometric_iterations, 1))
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

    def _refine_photometric(self, ref: PreparedFrame, cur: PreparedFrame, P: np.ndarray, us: np.ndarray,
                            vs: np.ndarray, T: np.ndarray, iterations: int | None = None
                            ) -> tuple[np.ndarray, np.ndarray, int, float] | None:
        """Gauss-Newton on ``I_cur(warp(x)) - I_ref(x)`` with ``J = grad(I_cur) . Q`` (see `OdometryConfig`),
        plus the depth residual when ``depth_term`` is on. Residuals are whitened by their robust scale, so
        the returned normal matrix is an information matrix.

        Args:
            P: (N, 3) reference points, metres; us, vs: (N,) their pixels; T: (4, 4) ``T_cur_ref`` estimate.

        Returns:
            ``(T_cur_ref, H (6, 6) information in [v, omega] order, iterations, fraction of the points inside the
            current image at the last iteration)``, or None when too few points stay inside it.
        """
        cfg = self.config
        fx, fy, cx, cy = ref.intrinsics
        h, w = ref.gray.shape
        if ref.gray_f32 is None or cur.interp is None:
            raise ValueError("frames must come from RgbdOdometry.prepare / prepare_working")
        use_depth = cfg.depth_term and cur.interp_depth is not None
        I0 = ref.gray_f32[vs, us].astype(np.float64)
        g0 = ref.grad[vs, us].astype(np.float64) if cfg.esm_gradient and ref.grad is not None else None
        b = float(cfg.border_px)
        n_iter = cfg.photometric_iterations if iterations is None else iterations
        Pt = np.ascontiguousarray(P.T)  # (3, N): small matrix products are much faster this way round
        n = Pt.shape[1]
        uv = np.empty((1, n, 2), np.float32)  # OpenCV map: one row of (u, v), the fastest remap layout
        H = np.eye(6)
        it = 0
        inside_ratio = 0.0
        for it in range(1, n_iter + 1):  # noqa: B007 (reported after the loop)
            P1 = T[:3, :3] @ Pt + T[:3, 3:4]
            z1 = P1[2]
            front = z1 > 1e-3
            z1s = np.where(front, z1, 1.0)
            rho = 1.0 / z1s
            x1, y1 = fx * P1[0] * rho, fy * P1[1] * rho
            uv[0, :, 0] = x1 + cx
            uv[0, :, 1] = y1 + cy
            mu, mv = uv[0, :, 0], uv[0, :, 1]
            inside = front & (mu >= b) & (mu <= w - 1 - b) & (mv >= b) & (mv <= h - 1 - b)
            n_inside = int(np.count_nonzero(inside))
            if n_inside < cfg.min_points:
                return None
            inside_ratio = n_inside / n
            # One bilinear lookup for grey, its gradient and depth.
            samples = cv2.remap(cur.interp, uv, None, cv2.INTER_LINEAR)[0].T  # (4, N) float32
            gx, gy = samples[1], samples[2]
            if g0 is not None:
                gx, gy = 0.5 * (gx + g0[:, 0]), 0.5 * (gy + g0[:, 1])
            r = samples[0] - I0
            sigma = _robust_scale(r[inside])
            wts = _robust_weights(np.abs(r / sigma), "huber", cfg.photometric_huber_k) * inside / sigma**2
            Qt = mf.motion_field_rows_np(x1, y1, rho, fx, fy)
            Jt = Qt[0] * gx + Qt[1] * gy  # (6, N): d I_cur(warp) / d delta
            Jw = Jt * wts
            H = Jw @ Jt.T
            rhs = -(Jw @ r)
            if use_depth:
                dsamp = cv2.remap(cur.interp_depth, uv, None, cv2.INTER_LINEAR)[0].T  # (4, N) float32
                # Valid only where every bilinear neighbour is (the validity map is eroded, so depth is clean).
                ok = inside & (dsamp[2] > 0.999)
                if int(np.count_nonzero(ok)) >= cfg.min_points:
                    rd = samples[3] - z1
                    sd = _robust_scale(rd[ok])
                    wd = cfg.depth_weight * _robust_weights(np.abs(rd / sd), "huber", cfg.photometric_huber_k) * ok / sd**2
                    Jd = Qt[0] * dsamp[0] + Qt[1] * dsamp[1]
                    # minus d Z_warped / d delta for P1 -> P1 + v + omega x P1.
                    Jd[2] -= 1.0
                    Jd[3] -= P1[1]
                    Jd[4] += P1[0]
                    Jdw = Jd * wd
                    H += Jdw @ Jd.T
                    rhs -= Jdw @ rd
            delta = _solve_equilibrated(H, rhs)
            T = se3_exp(delta) @ T
            if float(np.sqrt(delta @ delta)) < cfg.tol:
                break
        return T, H, it, inside_ratio
