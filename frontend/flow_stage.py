"""The flow stage of the flow front ends: reference points with their flow targets, and the robust rigid fit to them.

`sample_points` picks the reference pixels (the ``pixel_stride`` grid inside the border, with a usable depth);
`flow_samples` follows their flow into the current frame (`FlowSamples`), and `flow_irls` fits the camera motion to
the flow targets: robust Gauss-Newton (IRLS) of the exact rigid reprojection, whose Jacobian at the warped points
is the motion field ``Q`` (`cemslam.frontend.motion_field`). `flow_residual` is the flow residual of a motion, and
`reference_points` the sample points of a reference frame for the keyframe refinement, kept on the frame.

Poses here are ``T_cur_ref`` (4, 4): the scene motion in the camera frame, ``p_cur = T_cur_ref @ p_ref``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cemslam.frontend.edge_covariance import grid_neighbours, solve_equilibrated
from cemslam.frontend.frames import PreparedFrame
from cemslam.frontend.motion_field_np import motion_field_rows_np
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.frontend.photometric_refinement import robust_weights
from cemslam.geometry.lie import se3_exp

__all__ = ["FlowSamples", "backproject", "flow_irls", "flow_residual", "flow_samples", "reference_points",
           "sample_points"]


class FlowSamples(NamedTuple):
    """The flow stage's samples (`flow_samples`), one entry per sample each."""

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


def backproject(us: np.ndarray, vs: np.ndarray, Z: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """(N, 3) points, metres, in the camera frame, of the pixels ``(us, vs)`` (N,) at depths ``Z`` (N,) metres;
    ``intrinsics`` (4,) ``fx, fy, cx, cy``, pixels."""
    fx, fy, cx, cy = intrinsics
    return np.stack([(us - cx) * Z / fx, (vs - cy) * Z / fy, Z], axis=1)


def sample_points(config: OdometryConfig, ref: PreparedFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels ``(us, vs)`` (N,) int on the ``pixel_stride`` grid inside the border with a usable depth
    ``Z`` (N,) float64 metres (inside ``(depth_min_m, depth_max_m)``)."""
    h, w = ref.gray.shape
    st, b = config.pixel_stride, config.border_px
    vs, us = np.mgrid[b: h - b: st, b: w - b: st]
    us, vs = us.ravel(), vs.ravel()
    Z = ref.depth_m[vs, us].astype(np.float64)
    keep = (Z > config.depth_min_m) & (Z < config.depth_max_m)
    return us[keep], vs[keep], Z[keep]


def flow_samples(config: OdometryConfig, ref: PreparedFrame, cur: PreparedFrame, flow: np.ndarray) -> FlowSamples:
    """The flow stage's samples: `sample_points` of ``ref`` whose flow target stays ``border_px`` inside the image.

    Args:
        flow: (h, w, 2) pixels, ``ref`` to ``cur``, at working resolution.

    Returns:
        ``(us, vs)`` (N,) int reference pixels, ``P`` (N, 3) their points (metres), ``(u_obs, v_obs)`` (N,) their
        flow targets (pixels) and ``Zcur`` (N,) the current depth there (nearest pixel, metres, 0: none).
    """
    h, w = ref.gray.shape
    b = config.border_px
    us, vs, Z = sample_points(config, ref)
    fl = flow[vs, us].astype(np.float64)
    u_obs, v_obs = us + fl[:, 0], vs + fl[:, 1]
    keep = (u_obs >= b) & (u_obs <= w - 1 - b) & (v_obs >= b) & (v_obs <= h - 1 - b)
    us, vs, Z, u_obs, v_obs = us[keep], vs[keep], Z[keep], u_obs[keep], v_obs[keep]
    P = backproject(us, vs, Z, ref.intrinsics)
    Zcur = cur.depth_m[np.rint(v_obs).astype(np.int64), np.rint(u_obs).astype(np.int64)].astype(np.float64)
    return FlowSamples(us, vs, P, u_obs, v_obs, Zcur)


def flow_residual(P: np.ndarray, u_obs: np.ndarray, v_obs: np.ndarray, T: np.ndarray, intrinsics: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``(flow target - projection of T @ P`` (N, 2) pixels, depth of ``T @ P`` (N,) metres, at least 1 mm``).

    Args:
        P: (N, 3) reference points, metres; u_obs, v_obs: (N,) flow targets, pixels; T: (4, 4) ``T_cur_ref``;
        intrinsics: (4,) ``fx, fy, cx, cy``, pixels.
    """
    fx, fy, cx, cy = intrinsics
    P1 = P @ T[:3, :3].T + T[:3, 3]
    z1 = np.where(P1[:, 2] > 1e-3, P1[:, 2], 1e-3)
    return np.stack([u_obs - (fx * P1[:, 0] / z1 + cx), v_obs - (fy * P1[:, 1] / z1 + cy)], axis=1), z1


def flow_irls(config: OdometryConfig, P: np.ndarray, u_obs: np.ndarray, v_obs: np.ndarray, Zcur: np.ndarray,
              T: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:
    """Robust Gauss-Newton of the exact rigid reprojection on the flow targets (the flow stage).

    Each iteration warps ``P`` with the current ``T``, weighs the flow residuals (``config.robust`` with scale
    ``robust_k_px``; zero behind the camera and, with ``depth_check``, where the current depth disagrees with the
    warped depth) and applies the motion-field step ``T <- exp(delta) @ T`` (a left perturbation); it stops when
    ``|delta| < tol``, after ``max_iterations``, or when the weights sum to less than 6.

    Args:
        P: (N, 3) reference points, metres; u_obs, v_obs: (N,) their flow targets in the current frame, pixels;
        Zcur: (N,) the current depth at the targets, metres (0: none); T: (4, 4) initial ``T_cur_ref``;
        intrinsics: (4,) ``fx, fy, cx, cy``, pixels.

    Returns:
        ``(T_cur_ref, IRLS weights (N,), normal matrix (6, 6), iterations, converged)``; the weights and the normal
        matrix are those of the last iteration's linearisation.
    """
    fx, fy, cx, cy = intrinsics
    converged = False
    it = 0
    H = np.eye(6)
    w_all = np.zeros(P.shape[0])
    Pt = np.ascontiguousarray(P.T)  # (3, N): small matrix products are much faster this way round
    obs_u, obs_v = u_obs - cx, v_obs - cy
    Qt, Qw = np.empty((2, 6, P.shape[0])), np.empty((2, 6, P.shape[0]))  # (written in place each iteration)
    for it in range(1, config.max_iterations + 1):  # noqa: B007 (used after the loop)
        P1 = T[:3, :3] @ Pt + T[:3, 3:4]
        z1 = P1[2]
        front = z1 > 1e-3
        rho = 1.0 / np.where(front, z1, 1.0)
        x1, y1 = fx * P1[0] * rho, fy * P1[1] * rho
        ru, rv = obs_u - x1, obs_v - y1
        err = np.sqrt(ru * ru + rv * rv)
        w_all = robust_weights(err, config.robust, config.robust_k_px) * front
        if config.depth_check:
            bad = (Zcur > 0) & (np.abs(Zcur - z1) > config.depth_check_abs_m + config.depth_check_rel * z1)
            w_all = np.where(bad, 0.0, w_all)
        motion_field_rows_np(x1, y1, rho, fx, fy, out=Qt)
        np.multiply(Qt, w_all, out=Qw)
        H = Qw[0] @ Qt[0].T + Qw[1] @ Qt[1].T
        if float(w_all.sum()) < 6:
            break
        delta = solve_equilibrated(H, Qw[0] @ ru + Qw[1] @ rv)
        T = se3_exp(delta) @ T
        if float(np.sqrt(delta @ delta)) < config.tol:
            converged = True
            break
    return T, w_all, H, it, converged


def reference_points(config: OdometryConfig, ref: PreparedFrame
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """`sample_points` of ``ref`` as ``(us, vs, P (N, 3) metres, grid neighbours or None)``, kept in ``ref.cache``:
    a keyframe's are the same for every frame tracked against it (read-only). The neighbours
    (`cemslam.frontend.edge_covariance.grid_neighbours`) come only with ``covariance == "measured"``."""
    measured = config.covariance == "measured"  # (only the measured covariance needs the neighbours)
    key = ("reference_points", config.pixel_stride, config.border_px, config.depth_min_m, config.depth_max_m, measured)
    hit = ref.cache.get(key)
    if hit is None:
        us, vs, Z = sample_points(config, ref)
        P = backproject(us, vs, Z, ref.intrinsics)
        neighbours = grid_neighbours(us, vs, config.pixel_stride) if measured and us.size else None
        hit = ref.cache[key] = (us, vs, P, neighbours)
    return hit
