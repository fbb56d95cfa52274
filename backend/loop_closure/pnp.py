"""Geometric verification of a keyframe pair: PnP-RANSAC on ORB matches, LM refinement, reprojection covariance.

``T_a_b`` maps frame-b points into frame a; covariances are (6, 6) over the *right* perturbation
``T_true = T_i_j @ se3_exp(delta)``, ``delta = [v (m), omega (rad)]``, as `PoseGraph.add_between` takes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cemslam.backend.loop_closure.config import LoopClosureConfig
from cemslam.backend.loop_closure.matching import (
    KeyframeRecord,
    appearance_score,
    backproject,
    check_images,
    forward_matches,
    mutual_matches,
)
from cemslam.geometry.lie import hat, se3_inv


@dataclass
class LoopClosure:
    """A verified loop closure, ready for `PoseGraph.add_between(i, j, T_i_j, cov_v_omega, kind="loop")`.

    Attributes:
        i: Frame index of the older keyframe.
        j: Frame index of the current keyframe.
        T_i_j: (4, 4) float64 pose of the current camera in the older camera's frame (maps j-points to i).
        cov_v_omega: (6, 6) float64 covariance of the right perturbation ``T_true = T_i_j @ se3_exp(delta)``,
            ``delta = [v (m), omega (rad)]``.
        n_inliers: PnP inliers after refinement.
        inlier_ratio: ``n_inliers`` over the number of 3D-2D correspondences.
        rms_reproj_px: RMS reprojection error of the inliers in the current image, pixels.
        appearance_score: Appearance score of the pair (see `LoopClosureConfig.min_appearance_score`).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    cov_v_omega: np.ndarray
    n_inliers: int
    inlier_ratio: float
    rms_reproj_px: float
    appearance_score: float


def reproj_residuals(
    T_cur_old: np.ndarray, P_old: np.ndarray, uv_cur: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (N, 2) ``project(T_cur_old @ P) - uv`` in pixels and the points in the current frame (N, 3)."""
    q = P_old @ T_cur_old[:3, :3].T + T_cur_old[:3, 3]
    fx, fy, cx, cy = K
    z = np.where(np.abs(q[:, 2]) > 1e-9, q[:, 2], 1e-9)
    proj = np.stack([fx * q[:, 0] / z + cx, fy * q[:, 1] / z + cy], axis=1)
    r = proj - uv_cur
    r[q[:, 2] <= 1e-6] = 1e6  # behind the camera: never an inlier
    return r, q


def pnp_covariance(q_cur: np.ndarray, K: np.ndarray, residuals: np.ndarray, min_sigma_px: float) -> np.ndarray:
    """Covariance (6, 6) ``[v, omega]`` of the right perturbation of ``T_old_cur`` from the inliers.

    With ``T_old_cur_true = T_old_cur @ exp(delta)`` a point ``q = T_cur_old @ P`` moves to
    ``exp(-delta) q ~ q - v + hat(q) omega``, so ``d q / d delta = [-I, hat(q)]`` and the reprojection
    Jacobian is ``J_proj(q) @ [-I, hat(q)]``.
    """
    fx, fy = K[0], K[1]
    n = q_cur.shape[0]
    J = np.zeros((2 * n, 6))
    for k, (x, y, z) in enumerate(q_cur):
        Jp = np.array([[fx / z, 0.0, -fx * x / z**2], [0.0, fy / z, -fy * y / z**2]])
        J[2 * k : 2 * k + 2] = Jp @ np.hstack([-np.eye(3), hat(np.array([x, y, z]))])
    dof = max(2 * n - 6, 1)
    s2 = max(float(np.sum(residuals**2)) / dof, min_sigma_px**2)
    info = J.T @ J
    cov = s2 * np.linalg.inv(info)
    return 0.5 * (cov + cov.T)


def verify_pair(
    old: KeyframeRecord, cur: KeyframeRecord, config: LoopClosureConfig | None = None,
    forward: dict[int, int] | None = None,
) -> tuple[LoopClosure | None, str]:
    """Geometrically verify a keyframe pair with PnP-RANSAC (no pose prior, no jump check).

    ORB matches (Lowe's ratio test cur->old plus a mutual best-match check) are lifted to 3D with the OLD
    keyframe's depth; ``cv2.solvePnPRansac`` against the CURRENT keyframe's keypoints gives ``T_cur_old``,
    which is refined with ``cv2.solvePnPRefineLM`` on the inliers (inliers re-selected with the refined
    pose) and inverted to ``T_i_j = T_old_cur``.

    Args:
        old: Older keyframe ``i`` (its depth is used).
        cur: Current keyframe ``j`` (its 2D keypoints are used).
        config: Settings (defaults if None); uses the matching, depth, RANSAC, inlier and covariance fields.
        forward: The pair's `forward_matches` with ``config.ratio_test``, if already computed (the appearance
            gate's); computed here otherwise.

    Returns:
        ``(closure, reason)``: on success the `LoopClosure` and ``"ok"``; otherwise ``None`` and a short
        human-readable reason (e.g. ``"too few inliers: 12 < 40"``).

    Raises:
        ValueError: If a record's arrays have inconsistent shapes or the two keyframes share an index.
    """
    cfg = config or LoopClosureConfig()
    for name, rec in (("old", old), ("cur", cur)):
        if not isinstance(rec, KeyframeRecord):
            raise ValueError(f"{name} must be a KeyframeRecord, got {type(rec).__name__}")
        if rec.gray is not None and rec.depth_m is not None:
            check_images(rec.gray, rec.depth_m, rec.intrinsics)
        elif rec.points_cam is None and name == "old":
            raise ValueError(f"old keyframe {rec.index} has neither images nor keypoint points")
        uv, desc = np.asarray(rec.keypoints_uv), np.asarray(rec.descriptors)
        if uv.ndim != 2 or uv.shape[1] != 2 or desc.shape != (len(uv), 32) or desc.dtype != np.uint8:
            raise ValueError(
                f"{name}: keypoints_uv must be (N, 2) and descriptors (N, 32), got {rec.keypoints_uv.shape} and "
                f"{rec.descriptors.shape}"
            )
    if old.index == cur.index:
        raise ValueError(f"old and cur have the same index {old.index}")

    fwd = forward_matches(old, cur, cfg.ratio_test) if forward is None else forward
    score = appearance_score(old, cur, cfg.ratio_test, fwd)
    pairs = mutual_matches(old, cur, cfg.ratio_test, fwd)
    if len(pairs) < cfg.min_inliers:
        return None, f"too few mutual matches: {len(pairs)} < {cfg.min_inliers}"
    if old.points_cam is not None:
        P_old = old.points_cam[pairs[:, 0]].astype(np.float64)
        valid = np.all(np.isfinite(P_old), axis=1)
    else:
        P_old, valid = backproject(old, np.asarray(old.keypoints_uv[pairs[:, 0]], dtype=np.float64), cfg)
    P_old = P_old[valid]
    uv_cur = np.asarray(cur.keypoints_uv[pairs[valid, 1]], dtype=np.float64)
    n_corr = len(P_old)
    if n_corr < cfg.min_inliers:
        return None, f"too few matches with valid depth: {n_corr} < {cfg.min_inliers}"

    K = cur.intrinsics
    Kmat = np.array([[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]])
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        P_old, uv_cur, Kmat, None,
        iterationsCount=int(cfg.ransac_iterations), reprojectionError=float(cfg.ransac_reproj_px),
        confidence=float(cfg.ransac_confidence), flags=cv2.SOLVEPNP_EPNP,
    )  # fmt: skip
    if not ok or inl is None or len(inl) < 6:
        return None, "PnP-RANSAC found no pose"
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(P_old[inl], uv_cur[inl], Kmat, None, rvec, tvec)
    T_cur_old = np.eye(4)
    T_cur_old[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cur_old[:3, 3] = tvec.ravel()
    r, _ = reproj_residuals(T_cur_old, P_old, uv_cur, K)
    mask = np.linalg.norm(r, axis=1) <= cfg.ransac_reproj_px
    if mask.sum() >= 6:
        # One more refinement on the re-selected inliers.
        rvec, tvec = cv2.solvePnPRefineLM(P_old[mask], uv_cur[mask], Kmat, None, rvec, tvec)
        T_cur_old[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cur_old[:3, 3] = tvec.ravel()
        r, _ = reproj_residuals(T_cur_old, P_old, uv_cur, K)
        mask = np.linalg.norm(r, axis=1) <= cfg.ransac_reproj_px
    n_inl = int(mask.sum())
    ratio = n_inl / n_corr
    if n_inl < cfg.min_inliers:
        return None, f"too few inliers: {n_inl} < {cfg.min_inliers}"
    if ratio < cfg.min_inlier_ratio:
        return None, f"inlier ratio too low: {ratio:.2f} < {cfg.min_inlier_ratio}"
    r_in, q_in = reproj_residuals(T_cur_old, P_old[mask], uv_cur[mask], K)
    rms = float(np.sqrt(np.mean(np.sum(r_in**2, axis=1))))
    if cfg.covariance == "pnp":
        try:
            cov = cfg.cov_inflation * pnp_covariance(q_in, K, r_in, cfg.min_reproj_sigma_px)
        except np.linalg.LinAlgError:
            return None, "degenerate inlier geometry (singular PnP information matrix)"
        if not np.all(np.isfinite(cov)) or np.linalg.eigvalsh(cov)[0] <= 0:
            return None, "degenerate inlier geometry (covariance not positive definite)"
    else:
        cov = np.diag([cfg.cov_sigma_trans_m**2] * 3 + [cfg.cov_sigma_rot_rad**2] * 3)
    closure = LoopClosure(
        i=int(old.index), j=int(cur.index), T_i_j=se3_inv(T_cur_old), cov_v_omega=cov, n_inliers=n_inl,
        inlier_ratio=float(ratio), rms_reproj_px=rms, appearance_score=float(score),
    )  # fmt: skip
    return closure, "ok"
