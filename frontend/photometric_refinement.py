"""The front end's last stage: Gauss-Newton on the photometric (and depth) residuals of a rigid warp, and the robust
statistics it (and the flow stage) weighs residuals with.

`refine_photometric` refines a ``T_cur_ref`` estimate on ``I_cur(warp(x)) - I_ref(x)`` with ``J = grad(I_cur) . Q``
plus the depth residual, both whitened by their robust scale, and returns the information of the fit corrected
as `cemslam.frontend.edge_covariance` says. All twists are ``[v, omega]``.
"""

from __future__ import annotations

import cv2
import numpy as np

from cemslam.frontend.edge_covariance import (
    correlation_inflation,
    grid_neighbours,
    solve_equilibrated,
    split_inflation,
    systematic_inflation,
)
from cemslam.frontend.frames import PreparedFrame
from cemslam.frontend.motion_field_np import motion_field_rows_np
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.geometry.lie import se3_exp, se3_log

__all__ = ["depth_time_ratio", "photometric_misfit", "refine_photometric", "robust_scale", "robust_weights"]


def robust_scale(r: np.ndarray) -> float:
    """MAD-based standard deviation of residuals ``r`` (from at most ~4000 evenly spaced samples)."""
    r = r[:: max(1, r.size // 4000)]
    k = r.size // 2  # the (upper) median by one partial sort: several times faster than np.median
    med = np.partition(r, k)[k]
    return 1.4826 * float(np.partition(np.abs(r - med), k)[k]) + 1e-9


def robust_weights(err: np.ndarray, kind: str, k: float) -> np.ndarray:
    """IRLS weights of non-negative residual magnitudes ``err`` for ``kind`` ``"huber"``, ``"cauchy"`` or none."""
    if kind == "huber":
        if k >= 1e-12:  # min(1, k / err) in two passes (the same values as the general form below)
            return k / np.maximum(err, k)
        return np.where(err <= k, 1.0, k / np.maximum(err, 1e-12))
    if kind == "cauchy":
        return 1.0 / (1.0 + (err / k) ** 2)
    return np.ones_like(err)


def depth_time_ratio(ref: PreparedFrame, cur: PreparedFrame) -> float:
    """How much of the colour motion ``ref -> cur`` lies between the two depth captures: ``(t_d,cur - t_d,ref) /
    (t_c,cur - t_c,ref)``, clipped to [0, 2]; 1 when either frame's depth capture time is unknown.

    A sensor that captures depth and colour apart (TUM's Kinect, by an offset that changes from frame to frame, so
    that the interval between two depth images differs from that between their colour images) sees the camera
    move by a different amount between the two depth images; at constant velocity over the pair, the motion between
    them is the colour motion's twist times this ratio. Only differences of each stream's own timestamps enter, so a
    constant offset between the two streams' clocks changes nothing.
    """
    td0, td1 = ref.depth_timestamp_s, cur.depth_timestamp_s
    dt = cur.timestamp_s - ref.timestamp_s
    if td0 is None or td1 is None or not dt > 0:
        return 1.0
    return float(np.clip((td1 - td0) / dt, 0.0, 2.0))


def _warp(T: np.ndarray, Pt: np.ndarray, intrinsics: np.ndarray, shape: tuple[int, int], border: float,
          uv: np.ndarray, Qt: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Warp the points ``Pt`` (3, N) metres by ``T`` (4, 4): write their pixels into ``uv`` (1, N, 2) float32 (an
    OpenCV map) and, unless ``Qt`` is None, the motion-field rows there into ``Qt`` (2, 6, N); return ``(T @ P (3, N)
    metres, inside (N,) bool: in front of the camera and ``border`` pixels inside the ``shape`` (h, w) image)``."""
    fx, fy, cx, cy = intrinsics
    h, w = shape
    P1 = T[:3, :3] @ Pt + T[:3, 3:4]
    z1 = P1[2]
    front = z1 > 1e-3
    rho = 1.0 / np.where(front, z1, 1.0)
    x1, y1 = fx * P1[0] * rho, fy * P1[1] * rho
    uv[0, :, 0] = x1 + cx
    uv[0, :, 1] = y1 + cy
    mu, mv = uv[0, :, 0], uv[0, :, 1]
    if Qt is not None:
        motion_field_rows_np(x1, y1, rho, fx, fy, out=Qt)
    return P1, front & (mu >= border) & (mu <= w - 1 - border) & (mv >= border) & (mv <= h - 1 - border)


def refine_photometric(cfg: OdometryConfig, ref: PreparedFrame, cur: PreparedFrame, P: np.ndarray, us: np.ndarray,
                       vs: np.ndarray, T: np.ndarray, iterations: int | None = None,
                       neighbours: tuple[np.ndarray, np.ndarray] | None = None,
                       ) -> tuple[np.ndarray, np.ndarray, int, float] | None:
    """Gauss-Newton on ``I_cur(warp(x)) - I_ref(x)`` with ``J = grad(I_cur) . Q`` (see `OdometryConfig`),
    plus the depth residual when ``depth_term`` is on. Residuals are whitened by their robust scale, so
    the returned normal matrix is an information matrix. The depth residual compares the two depth images under
    the motion between their own capture times (the twist times `depth_time_ratio`: the colour motion when the
    depth images are as far apart in time as the colour images).

    Args:
        P: (N, 3) reference points, metres; us, vs: (N,) their pixels; T: (4, 4) ``T_cur_ref`` estimate.
        neighbours: `grid_neighbours` of ``us, vs`` if known (computed here otherwise).

    Returns:
        ``(T_cur_ref, H (6, 6) information in [v, omega] order, iterations, fraction of the points inside the
        current image at the last iteration)``, or None when too few points stay inside it.
    """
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
    # (6, N) work arrays written in place each iteration (fresh temporaries of this size cost more than the
    # arithmetic: a new allocation, its pages, the cache); after the loop they hold the last iteration's values.
    Qt = np.empty((2, 6, n))
    Jt, Jw, tmp = np.empty((6, n)), np.empty((6, n)), np.empty((6, n))
    Jd, Jdw = (np.empty((6, n)), np.empty((6, n))) if use_depth else (Jt, Jw)
    k_depth = depth_time_ratio(ref, cur) if use_depth else 1.0
    if k_depth != 1.0:
        uvd, Qdt = np.empty((1, n, 2), np.float32), np.empty((2, 6, n))
    H = np.eye(6)
    it = 0
    inside_ratio = 0.0
    for it in range(1, n_iter + 1):  # noqa: B007 (reported after the loop)
        P1, inside = _warp(T, Pt, ref.intrinsics, (h, w), b, uv, Qt)
        z1 = P1[2]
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
        sigma = robust_scale(r[inside])
        z = r / sigma  # (whitened)
        wts = robust_weights(np.abs(z), "huber", cfg.photometric_huber_k) * inside / sigma**2
        np.multiply(Qt[0], gx, out=Jt)  # (6, N): d I_cur(warp) / d delta = Qt[0] gx + Qt[1] gy
        Jt += np.multiply(Qt[1], gy, out=tmp)
        np.multiply(Jt, wts, out=Jw)
        # Each term's information and gradient, kept for the measured covariance after the last iteration.
        H_p, g_p = Jw @ Jt.T, -(Jw @ r)
        H, rhs = H_p, g_p
        depth_used = False
        if use_depth:
            if k_depth == 1.0:  # (depth captured with colour: the colour warp's lookups serve)
                P1d, z1d, okd, dsamp = P1, z1, inside, cv2.remap(cur.interp_depth, uv, None, cv2.INTER_LINEAR)[0].T
                depth_cur, Qd = samples[3], Qt
            else:  # the motion between the depth captures: its own warp and lookups
                P1d, okd = _warp(se3_exp(k_depth * se3_log(T)), Pt, ref.intrinsics, (h, w), b, uvd, Qdt)
                z1d, Qd = P1d[2], Qdt
                dsamp = cv2.remap(cur.interp_depth, uvd, None, cv2.INTER_LINEAR)[0].T
                depth_cur = cv2.remap(cur.interp, uvd, None, cv2.INTER_LINEAR)[0, :, 3]
            # Valid only where every bilinear neighbour is (the validity map is eroded, so depth is clean).
            ok = okd & (dsamp[2] > 0.999)
            if int(np.count_nonzero(ok)) >= cfg.min_points:
                depth_used = True
                rd = depth_cur - z1d
                sd = robust_scale(rd[ok])
                zd = rd / sd
                wd = cfg.depth_weight * robust_weights(np.abs(zd), "huber", cfg.photometric_huber_k) * ok / sd**2
                np.multiply(Qd[0], dsamp[0], out=Jd)
                Jd += np.multiply(Qd[1], dsamp[1], out=tmp)
                # minus d Z_warped / d delta for P1 -> P1 + v + omega x P1.
                Jd[2] -= 1.0
                Jd[3] -= P1d[1]
                Jd[4] += P1d[0]
                if k_depth != 1.0:  # (the depth warp moves k_depth times the update, to first order)
                    Jd *= k_depth
                np.multiply(Jd, wd, out=Jdw)
                H_d, g_d = Jdw @ Jd.T, -(Jdw @ rd)
                H, rhs = H_p + H_d, g_p + g_d
        delta = solve_equilibrated(H, rhs)
        T = se3_exp(delta) @ T
        if float(np.sqrt(delta @ delta)) < cfg.tol:
            break
    if cfg.covariance == "measured":  # see `cemslam.frontend.edge_covariance`
        if neighbours is None:
            neighbours = grid_neighbours(us, vs, cfg.pixel_stride)
        H = H_p / correlation_inflation(z, inside, neighbours)
        if depth_used:
            H = H + H_d / correlation_inflation(zd, ok, neighbours)
            # (times measured_cov_scale in _covariance_from_information: the covariance is the corrected one
            # times systematic_inflation)
            split = split_inflation(H_p, g_p, H_d, g_d, cfg.depth_weight)
            H = H * (cfg.measured_cov_scale / systematic_inflation(split, cfg.measured_cov_scale))
    return T, H, it, inside_ratio


def photometric_misfit(ref: PreparedFrame, cur: PreparedFrame, P: np.ndarray, us: np.ndarray, vs: np.ndarray,
                       T: np.ndarray, border_px: float) -> float:
    """Median ``|I_cur(warp(x)) - I_ref(x)|`` (grey levels) of the points ``P`` (N, 3) metres at pixels ``us, vs``
    (N,) under ``T`` (4, 4) ``T_cur_ref``, over those that land ``border_px`` inside the current image: one number
    to compare two refinements of a pair by (each refinement weighs its residuals by its own robust scale). inf
    when fewer than a tenth of the points land inside."""
    if ref.gray_f32 is None or cur.interp is None:
        raise ValueError("frames must come from RgbdOdometry.prepare / prepare_working")
    n = P.shape[0]
    uv = np.empty((1, n, 2), np.float32)
    _, inside = _warp(T, np.ascontiguousarray(P.T), ref.intrinsics, ref.gray.shape, border_px, uv, None)
    if int(np.count_nonzero(inside)) < max(1, n // 10):
        return float("inf")
    grey = cv2.remap(cur.interp, uv, None, cv2.INTER_LINEAR)[0, :, 0]
    return float(np.median(np.abs(grey - ref.gray_f32[vs, us])[inside]))
