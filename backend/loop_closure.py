"""Loop-closure detection for the pose graph: ORB appearance candidates + PnP-RANSAC geometric verification.

Conventions (see `cemslam.geometry.lie` and `cemslam.backend.pose_graph`):
  * ``T_a_b`` maps frame-b points into frame a; ``T_world_kf`` maps keyframe-camera points to world points.
    Camera frames are pinhole, x right, y down, z forward; translations in metres, rotations in radians.
  * A `LoopClosure` between an older keyframe ``i`` and the current keyframe ``j`` carries ``T_i_j`` and a
    (6, 6) covariance ``cov_v_omega`` of the *right* perturbation ``T_true = T_i_j @ se3_exp(delta)``,
    twist ordered ``[v, omega]`` -- exactly what `PoseGraph.add_between(i, j, T_i_j, cov_v_omega)` takes.

Pipeline of `LoopClosureDetector.detect`:
  1. Candidates: stored keyframes at least ``min_frame_gap`` frames older than the current one whose
     *estimated* pose is within ``max_distance_m`` / ``max_angle_deg`` of the current estimate, and whose
     appearance score (fraction of ORB features passing Lowe's ratio test, see `LoopClosureConfig`) is at
     least ``min_appearance_score``; best score first, at most ``max_candidates``.
  2. Verification (`verify_pair`): ratio-test + mutual ORB matches, 3D points back-projected from the OLD
     keyframe's depth, ``cv2.solvePnPRansac`` against the CURRENT keyframe's keypoints (gives
     ``T_cur_old``), Levenberg-Marquardt refinement on the inliers, covariance from the reprojection
     Jacobian; ``T_i_j = T_old_cur = inv(T_cur_old)``.
  3. Acceptance: enough inliers and a pose that agrees with the current estimate within the jump limits.

The back end never imports `cemslam.frontend`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from cemslam.geometry.lie import hat, rotation_angle_deg, se3_inv

logger = logging.getLogger(__name__)

_COVARIANCE_MODES = ("pnp", "fixed")


@dataclass
class LoopClosureConfig:
    """Settings of `LoopClosureDetector` and `verify_pair`.

    Attributes:
        enabled: When False, `LoopClosureDetector.detect` returns no closures (keyframes are still stored).
        n_features: ORB features detected per keyframe (``cv2.ORB_create(nfeatures=...)``).
        min_frame_gap: A candidate keyframe must be at least this many frames older than the current one
            (``current.index - old.index >= min_frame_gap``), so consecutive odometry links are not
            re-detected as loops. Must be >= 1.
        max_distance_m: Pose-proximity gate: distance between the *estimated* camera centres of the
            candidate and the current keyframe, metres; 0 disables the gate.
        max_angle_deg: Pose-proximity gate: angle of the estimated relative rotation, degrees; 0 disables it.
        ratio_test: Lowe's ratio: a match is kept when its Hamming distance is below ``ratio_test`` times
            the second-best distance.
        min_appearance_score: Appearance gate in [0, 1]. The score is the fraction of the current
            keyframe's ORB descriptors whose nearest neighbour in the candidate passes Lowe's ratio test
            (denominator ``max(n_cur, n_old)``, so a feature-poor keyframe cannot reach a high score from its
            few features and crowd better candidates out of ``max_candidates``). Chosen over a bag-of-words
            score because it needs no trained vocabulary (none ships with cemslam, and one trained on
            synthetic rooms would not transfer), it is deterministic, it uses the very descriptors the
            verification needs anyway, and its cost (one brute-force k=2 Hamming match per candidate, about
            1 ms at 500-1000 features) is bounded because the pose gate runs first. Measured on
            ``samples/synth_room`` (320x240): random noise 0.002, a mirrored frame 0.06, overlapping views
            0.2-0.7; the default 0.08 sits between.
        max_candidates: At most this many candidates (best appearance first) are verified per `detect`.
        min_inliers: Fewest PnP inliers (after refinement) for an accepted closure.
        min_inlier_ratio: Fewest inliers as a fraction of the 3D-2D correspondences, in [0, 1].
        ransac_reproj_px: RANSAC inlier threshold on the reprojection error, pixels; also the inlier
            threshold after refinement.
        ransac_iterations: RANSAC iterations of ``cv2.solvePnPRansac``.
        ransac_confidence: RANSAC confidence of ``cv2.solvePnPRansac``, in (0, 1).
        min_depth_m: Old-keyframe depths below this are ignored, metres.
        max_depth_m: Old-keyframe depths above this are ignored, metres.
        max_depth_jump_rel: A keypoint is dropped when the depth range in its 3x3 neighbourhood exceeds this
            fraction of its depth (a depth edge: its back-projection is unreliable).
        max_translation_jump_m: Reject a verified closure whose translation differs from the estimated
            relative pose ``inv(T_world_i) @ T_world_j`` by more than this, metres; 0 disables the check.
        max_rotation_jump_deg: Same for the rotation angle of ``inv(T_est_i_j) @ T_i_j``, degrees; 0 disables.
        covariance: ``"pnp"`` (preferred): ``cov = s^2 (J^T J)^-1`` where J (2N, 6) is the Jacobian of the
            inliers' reprojection errors in the current image w.r.t. the right perturbation ``delta`` of
            ``T_i_j`` and ``s^2 = max(sum r^2 / (2N - 6), min_reproj_sigma_px^2)`` their residual variance
            (the old keyframe's 3D points are treated as exact, so this is optimistic for noisy depth: the
            floor and the pose graph's robust kernel guard against that). ``"fixed"``: diagonal with
            ``cov_sigma_trans_m`` / ``cov_sigma_rot_rad``.
        min_reproj_sigma_px: Floor of the residual standard deviation used by the ``"pnp"`` covariance, pixels.
        cov_inflation: Variance multiplier applied to the ``"pnp"`` covariance (>= 1). The raw Jacobian
            covariance treats residuals as independent and the old 3D points as exact, but keypoint
            quantisation on coarse ORB pyramid levels and depth sampled at rounded pixels give correlated
            errors: on ``samples/synth_room`` (15 closures, 40-120 inliers, baselines up to 0.3 m / 24 deg)
            the raw covariance gave squared Mahalanobis errors up to 31 (6 dof); x4 brings them under 8.
        cov_sigma_trans_m: Per-axis translation standard deviation of the ``"fixed"`` covariance, metres.
        cov_sigma_rot_rad: Per-axis rotation standard deviation of the ``"fixed"`` covariance, radians.
        max_appearance_checks: Of the stored keyframes that pass the frame-gap and pose gates, only this
            many (nearest in estimated pose first: distance in metres + angle / 45 deg) get an appearance
            score, so the cost per keyframe stays bounded when a long run keeps revisiting a place; 0 scores
            all of them.
        keep_images: Keyframes (the most recent ones) whose grey and depth images stay in memory; older ones
            keep only their ORB keypoints, descriptors and keypoint 3D points (all PnP verification needs),
            about 50 KB instead of ~430 KB at 320x240. The pipeline re-reads the image of an older keyframe
            when it verifies a loop with it densely. 0 keeps every image.
        max_keyframes: At most this many keyframes are stored (0: no limit; ~50 KB each at 1000 features,
            so 500 hold ~25 MB). Beyond it, the stored keyframe
            whose estimated pose (at insertion) is nearest to another stored one's is dropped: the most
            redundant place goes first, so the database covers the explored space with bounded memory.
        min_keyframes_between_closures: After a keyframe that closed a loop, the next this many keyframes
            look for none (the pipeline skips `LoopClosureDetector.detect`; they are still stored). 0 detects at
            every keyframe. On revisit-heavy runs nearly every keyframe closes a loop, and each closure adds
            fill-in to ISAM2 and a verification to the frame's latency. Measured at 3 (against 0): 7-Scenes
            optimized ATE 0.0260 m (0.0264), 6 closures (15), 47 fps (40); 10,000-frame synthetic scaling run
            95 closures (295), optimized ATE 0.0028 m either way, peak RSS +16 % from 1,000 frames (+21 %).
    """

    enabled: bool = True
    n_features: int = 1000
    min_frame_gap: int = 30
    max_distance_m: float = 1.0
    max_angle_deg: float = 45.0
    ratio_test: float = 0.8
    min_appearance_score: float = 0.08
    max_candidates: int = 3
    min_inliers: int = 40
    min_inlier_ratio: float = 0.2
    ransac_reproj_px: float = 3.0
    ransac_iterations: int = 200
    ransac_confidence: float = 0.999
    min_depth_m: float = 0.1
    max_depth_m: float = 8.0
    max_depth_jump_rel: float = 0.05
    max_translation_jump_m: float = 0.5
    max_rotation_jump_deg: float = 20.0
    covariance: str = "pnp"
    min_reproj_sigma_px: float = 0.3
    cov_inflation: float = 4.0
    cov_sigma_trans_m: float = 0.02
    cov_sigma_rot_rad: float = 0.01
    max_appearance_checks: int = 20
    keep_images: int = 20
    max_keyframes: int = 500
    min_keyframes_between_closures: int = 3

    def __post_init__(self) -> None:
        """Validate the settings.

        Raises:
            ValueError: If a value is of the wrong kind, non-finite or out of range.
        """
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be a bool, got {self.enabled!r}")
        for name, low in (("n_features", 10), ("min_frame_gap", 1), ("max_candidates", 1), ("min_inliers", 6),
                          ("ransac_iterations", 1), ("max_appearance_checks", 0), ("keep_images", 0),
                          ("max_keyframes", 0), ("min_keyframes_between_closures", 0)):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        for name in ("max_distance_m", "max_angle_deg", "max_translation_jump_m", "max_rotation_jump_deg",
                     "min_depth_m", "max_depth_jump_rel"):  # fmt: skip
            _check_float(name, getattr(self, name), 0.0, np.inf)
        for name in ("ransac_reproj_px", "max_depth_m", "min_reproj_sigma_px", "cov_sigma_trans_m", "cov_sigma_rot_rad"):
            _check_float(name, getattr(self, name), 0.0, np.inf, strict_low=True)
        for name in ("min_appearance_score", "min_inlier_ratio"):
            _check_float(name, getattr(self, name), 0.0, 1.0)
        _check_float("ratio_test", self.ratio_test, 0.0, 1.0, strict_low=True)
        _check_float("ransac_confidence", self.ransac_confidence, 0.0, 1.0, strict_low=True)
        if self.ransac_confidence >= 1.0:
            raise ValueError(f"ransac_confidence must be < 1, got {self.ransac_confidence!r}")
        _check_float("cov_inflation", self.cov_inflation, 1.0, np.inf)
        if self.max_depth_m <= self.min_depth_m:
            raise ValueError(f"max_depth_m ({self.max_depth_m}) must exceed min_depth_m ({self.min_depth_m})")
        if self.covariance not in _COVARIANCE_MODES:
            raise ValueError(f"covariance must be one of {_COVARIANCE_MODES}, got {self.covariance!r}")


def _check_float(name: str, value: object, low: float, high: float, strict_low: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or v > high or v < low or (strict_low and v <= low):
        op = ">" if strict_low else ">="
        raise ValueError(f"{name} must be finite, {op} {low} and <= {high}, got {value!r}")


@dataclass
class KeyframeRecord:
    """A stored keyframe: images and ORB features only (no colour, no point cloud).

    Attributes:
        index: Frame index in the sequence (monotonic in time).
        gray: (H, W) uint8 grey image; None once dropped (``LoopClosureConfig.keep_images``).
        depth_m: (H, W) float32 z-depth, metres, 0 = invalid, registered to ``gray``; None once dropped.
        intrinsics: (4,) float64 ``fx fy cx cy``, pixels.
        keypoints_uv: (N, 2) ORB keypoint positions ``(u, v)`` = (column, row), pixels.
        descriptors: (N, 32) uint8 ORB descriptors (row k belongs to keypoint k); (0, 32) if none.
        points_cam: (N, 3) float32 keypoints back-projected with ``depth_m`` (camera frame, metres), NaN
            where the depth is unusable (see `LoopClosureConfig`); None: computed from ``depth_m`` on use.
        T_world_kf: (4, 4) pose estimate when stored (for ``max_keyframes``), or None.
    """

    index: int
    gray: np.ndarray | None
    depth_m: np.ndarray | None
    intrinsics: np.ndarray
    keypoints_uv: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    descriptors: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 32), dtype=np.uint8))
    points_cam: np.ndarray | None = field(repr=False, default=None)
    T_world_kf: np.ndarray | None = field(repr=False, default=None)

    def drop_images(self) -> None:
        """Free ``gray`` and ``depth_m`` (keeping the keypoints' 3D points, all PnP verification needs)."""
        if self.depth_m is not None and self.points_cam is None:
            self.points_cam = _keypoint_points(self, LoopClosureConfig())
        self.gray = None
        self.depth_m = None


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


# --------------------------------------------------------------------------------------------------
# Features
# --------------------------------------------------------------------------------------------------


def _check_images(
    gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gray = np.asarray(gray)
    depth = np.asarray(depth_m)
    K = np.asarray(intrinsics, dtype=np.float64)
    if gray.ndim != 2 or gray.dtype != np.uint8 or min(gray.shape) < 16:
        raise ValueError(f"gray must be an (H, W) uint8 image with H, W >= 16, got {gray.dtype} {gray.shape}")
    if depth.shape != gray.shape:
        raise ValueError(f"depth_m must have the shape of gray {gray.shape}, got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth_m must be floating point metres, got {depth.dtype}")
    if K.shape != (4,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[1] <= 0:
        raise ValueError(f"intrinsics must be (4,) finite fx fy cx cy with fx, fy > 0, got {K.shape} {K.tolist()}")
    depth = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return np.ascontiguousarray(gray), depth, K


def make_keyframe(
    index: int, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, n_features: int = 1000,
    config: LoopClosureConfig | None = None,
) -> KeyframeRecord:
    """Build a `KeyframeRecord` and compute its ORB features (and, with ``config``, their 3D points) once.

    Args:
        index: Frame index (>= 0).
        gray: (H, W) uint8 grey image (H, W >= 16).
        depth_m: (H, W) float z-depth, metres, 0 (or NaN) = invalid.
        intrinsics: (4,) ``fx fy cx cy``, pixels.
        n_features: ORB features to detect.
        config: depth rules for the keypoints' 3D points (``points_cam``); None leaves them to be computed
            on use.

    Returns:
        The record; ``gray``/``depth_m`` are copies, ``depth_m`` float32 with NaN/inf set to 0.

    Raises:
        ValueError: On a negative index or bad shapes/dtypes.
    """
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f"index must be a non-negative integer, got {index!r}")
    gray, depth, K = _check_images(gray, depth_m, intrinsics)
    orb = cv2.ORB_create(nfeatures=int(n_features))
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        uv = np.zeros((0, 2))
        desc = np.zeros((0, 32), dtype=np.uint8)
    else:
        uv = np.array([kp.pt for kp in kps], dtype=np.float64).reshape(-1, 2)
    rec = KeyframeRecord(int(index), gray.copy(), depth.copy(), K.copy(), uv.astype(np.float32),
                         np.ascontiguousarray(desc))
    if config is not None:
        rec.points_cam = _keypoint_points(rec, config)
    return rec


def _keypoint_points(rec: KeyframeRecord, config: LoopClosureConfig) -> np.ndarray:
    """(N, 3) float32 3D points of ``rec``'s keypoints (NaN where unusable), from its depth image."""
    pts, valid = _backproject(rec, np.asarray(rec.keypoints_uv, dtype=np.float64), config)
    pts = pts.astype(np.float32)
    pts[~valid] = np.nan
    return pts


def _ratio_matches(desc_q: np.ndarray, desc_t: np.ndarray, ratio: float) -> dict[int, int]:
    """Query->train matches passing Lowe's ratio test, as ``{query_idx: train_idx}``."""
    if len(desc_q) < 2 or len(desc_t) < 2:
        return {}
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    out: dict[int, int] = {}
    for pair in matcher.knnMatch(desc_q, desc_t, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            out[pair[0].queryIdx] = pair[0].trainIdx
    return out


def appearance_score(old: KeyframeRecord, cur: KeyframeRecord, ratio_test: float = 0.8) -> float:
    """Fraction of ORB descriptors of ``cur`` whose best match in ``old`` passes Lowe's ratio test.

    Args:
        old: Older keyframe.
        cur: Current keyframe.
        ratio_test: Lowe's ratio, in (0, 1].

    Returns:
        Score in [0, 1] (matches over ``max(n_cur, n_old)``); 0 when either has fewer than 2 features.
    """
    if min(len(old.descriptors), len(cur.descriptors)) < 2:
        return 0.0
    n = max(len(old.descriptors), len(cur.descriptors))
    return min(1.0, len(_ratio_matches(cur.descriptors, old.descriptors, ratio_test)) / n)


def _mutual_matches(old: KeyframeRecord, cur: KeyframeRecord, ratio: float) -> np.ndarray:
    """(M, 2) int index pairs ``(old_idx, cur_idx)``: ratio test cur->old, and mutual best match old->cur."""
    fwd = _ratio_matches(cur.descriptors, old.descriptors, ratio)
    if not fwd:
        return np.zeros((0, 2), dtype=np.int64)
    bwd = {m.queryIdx: m.trainIdx for m in cv2.BFMatcher(cv2.NORM_HAMMING).match(old.descriptors, cur.descriptors)}
    pairs = [(o, c) for c, o in fwd.items() if bwd.get(o) == c]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _backproject(old: KeyframeRecord, uv: np.ndarray, config: LoopClosureConfig) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3) in the old camera frame for keypoints ``uv`` (N, 2), and the (N,) validity mask."""
    if old.depth_m is None:
        raise ValueError(f"keyframe {old.index} has neither a depth image nor keypoint points")
    h, w = old.depth_m.shape
    col = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    z = old.depth_m[row, col].astype(np.float64)
    valid = (z >= config.min_depth_m) & (z <= config.max_depth_m) & (z > 0)
    # Depth edges: the 3x3 neighbourhood (invalid pixels count as a jump) must be consistent.
    kernel = np.ones((3, 3), np.uint8)
    d = old.depth_m
    d_max = cv2.dilate(d, kernel)
    d_min = cv2.erode(np.where(d > 0, d, np.float32(np.inf)).astype(np.float32), kernel)
    rng = d_max[row, col].astype(np.float64) - d_min[row, col].astype(np.float64)
    valid &= np.isfinite(rng) & (rng <= config.max_depth_jump_rel * np.maximum(z, 1e-9))
    fx, fy, cx, cy = old.intrinsics
    pts = np.stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z], axis=1)
    return pts, valid


# --------------------------------------------------------------------------------------------------
# Geometric verification
# --------------------------------------------------------------------------------------------------


def _reproj_residuals(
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


def _pnp_covariance(q_cur: np.ndarray, K: np.ndarray, residuals: np.ndarray, min_sigma_px: float) -> np.ndarray:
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
    old: KeyframeRecord, cur: KeyframeRecord, config: LoopClosureConfig | None = None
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
            _check_images(rec.gray, rec.depth_m, rec.intrinsics)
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

    score = appearance_score(old, cur, cfg.ratio_test)
    pairs = _mutual_matches(old, cur, cfg.ratio_test)
    if len(pairs) < cfg.min_inliers:
        return None, f"too few mutual matches: {len(pairs)} < {cfg.min_inliers}"
    if old.points_cam is not None:
        P_old = old.points_cam[pairs[:, 0]].astype(np.float64)
        valid = np.all(np.isfinite(P_old), axis=1)
    else:
        P_old, valid = _backproject(old, np.asarray(old.keypoints_uv[pairs[:, 0]], dtype=np.float64), cfg)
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
    r, _ = _reproj_residuals(T_cur_old, P_old, uv_cur, K)
    mask = np.linalg.norm(r, axis=1) <= cfg.ransac_reproj_px
    if mask.sum() >= 6:
        # One more refinement on the re-selected inliers.
        rvec, tvec = cv2.solvePnPRefineLM(P_old[mask], uv_cur[mask], Kmat, None, rvec, tvec)
        T_cur_old[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cur_old[:3, 3] = tvec.ravel()
        r, _ = _reproj_residuals(T_cur_old, P_old, uv_cur, K)
        mask = np.linalg.norm(r, axis=1) <= cfg.ransac_reproj_px
    n_inl = int(mask.sum())
    ratio = n_inl / n_corr
    if n_inl < cfg.min_inliers:
        return None, f"too few inliers: {n_inl} < {cfg.min_inliers}"
    if ratio < cfg.min_inlier_ratio:
        return None, f"inlier ratio too low: {ratio:.2f} < {cfg.min_inlier_ratio}"
    r_in, q_in = _reproj_residuals(T_cur_old, P_old[mask], uv_cur[mask], K)
    rms = float(np.sqrt(np.mean(np.sum(r_in**2, axis=1))))
    if cfg.covariance == "pnp":
        try:
            cov = cfg.cov_inflation * _pnp_covariance(q_in, K, r_in, cfg.min_reproj_sigma_px)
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


# --------------------------------------------------------------------------------------------------
# Detector
# --------------------------------------------------------------------------------------------------


def _check_pose(name: str, T: object) -> np.ndarray:
    A = np.asarray(T, dtype=np.float64)
    if A.shape != (4, 4) or not np.all(np.isfinite(A)):
        raise ValueError(f"{name} must be a finite (4, 4) transform, got shape {A.shape}")
    return A


class LoopClosureDetector:
    """Stores keyframes (grey, depth, ORB features) and finds verified loop closures for a new keyframe.

    Typical use, once per new keyframe ``k``::

        rec = detector.add_keyframe(k, gray, depth_m, intrinsics)
        for lc in detector.detect(rec, estimates):          # estimates: {index: T_world_kf}
            graph.add_between(lc.i, lc.j, lc.T_i_j, lc.cov_v_omega, robust=True, kind="loop")

    Args:
        config: Settings (defaults if None).
    """

    def __init__(self, config: LoopClosureConfig | None = None) -> None:
        self.config = config or LoopClosureConfig()
        self._keyframes: dict[int, KeyframeRecord] = {}
        self._with_images: list[int] = []  # indices of the records that still hold images, oldest first
        self._nn: dict[int, tuple[float, int]] = {}  # index -> (place cost, index) of its nearest stored keyframe

    @property
    def keyframes(self) -> dict[int, KeyframeRecord]:
        """The stored keyframes by frame index (do not modify)."""
        return self._keyframes

    def __len__(self) -> int:
        return len(self._keyframes)

    def add_keyframe(self, index: int, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray,
                     T_world_kf: np.ndarray | None = None) -> KeyframeRecord:
        """Store a keyframe and compute its ORB features and their 3D points.

        Keeps memory bounded by the config: images of all but the ``keep_images`` most recent keyframes
        are dropped, and beyond ``max_keyframes`` the most redundant stored keyframe is forgotten.

        Args:
            index: Frame index (>= 0, not stored yet).
            gray: (H, W) uint8 grey image.
            depth_m: (H, W) float z-depth, metres, 0 = invalid.
            intrinsics: (4,) ``fx fy cx cy``, pixels.
            T_world_kf: (4, 4) current pose estimate (used by ``max_keyframes``; None: never dropped first).

        Returns:
            The stored `KeyframeRecord`.

        Raises:
            ValueError: On bad shapes/dtypes, a negative index or an index already stored.
        """
        if isinstance(index, (int, np.integer)) and int(index) in self._keyframes:
            raise ValueError(f"keyframe {index} is already stored")
        rec = make_keyframe(index, gray, depth_m, intrinsics, self.config.n_features, self.config)
        # Make room first, so the keyframes queried before (the previous current ones) may go, never this one.
        while 0 < self.config.max_keyframes <= len(self._keyframes):
            self._forget_most_redundant()
        if T_world_kf is not None:
            rec.T_world_kf = _check_pose("T_world_kf", T_world_kf).copy()
        self._keyframes[rec.index] = rec
        self._with_images.append(rec.index)
        if self.config.max_keyframes > 0:
            self._track_place(rec)
        keep = self.config.keep_images
        while keep > 0 and len(self._with_images) > keep:
            old = self._keyframes.get(self._with_images.pop(0))
            if old is not None:
                old.drop_images()
        logger.debug("keyframe %d stored with %d ORB features", rec.index, len(rec.keypoints_uv))
        return rec

    def _place_cost(self, rec: KeyframeRecord, others: list[KeyframeRecord]) -> np.ndarray:
        """Pose distance (metres + viewing-direction angle / 45 deg) of ``rec`` to each of ``others``."""
        if rec.T_world_kf is None or not others:
            return np.full(len(others), np.inf)
        pos = np.stack([o.T_world_kf[:3, 3] if o.T_world_kf is not None else np.full(3, np.inf) for o in others])
        fwd = np.stack([o.T_world_kf[:3, 2] if o.T_world_kf is not None else np.zeros(3) for o in others])
        dist = np.linalg.norm(pos - rec.T_world_kf[:3, 3], axis=1)
        ang = np.degrees(np.arccos(np.clip(fwd @ rec.T_world_kf[:3, 2], -1.0, 1.0)))
        return np.where(np.isfinite(dist), dist + ang / 45.0, np.inf)

    def _track_place(self, rec: KeyframeRecord) -> None:
        """Update the nearest-neighbour place costs with the new record (O(stored) per keyframe)."""
        others = [r for r in self._keyframes.values() if r.index != rec.index]
        cost = self._place_cost(rec, others)
        best = (np.inf, -1)
        for o, c in zip(others, cost, strict=True):
            if c < self._nn.get(o.index, (np.inf, -1))[0]:
                self._nn[o.index] = (float(c), rec.index)
            if c < best[0]:
                best = (float(c), o.index)
        self._nn[rec.index] = best

    def _forget_most_redundant(self) -> None:
        """Drop the stored keyframe nearest in pose to another stored keyframe.

        Of the nearest pair the newer one goes (the older view keeps the larger loops); records whose
        nearest neighbour was dropped get theirs recomputed.
        """
        pairs = [(c, idx, nb) for idx, (c, nb) in self._nn.items() if idx in self._keyframes]
        if not pairs or not np.isfinite(min(pairs)[0]):
            victim = min(self._keyframes)
        else:
            _, a, b = min(pairs)
            victim = max(a, b) if b in self._keyframes else a
        del self._keyframes[victim]
        self._nn.pop(victim, None)
        if victim in self._with_images:
            self._with_images.remove(victim)
        stale = [idx for idx, (_, nb) in self._nn.items() if nb == victim]
        for idx in stale:
            rec = self._keyframes[idx]
            others = [r for r in self._keyframes.values() if r.index != idx]
            cost = self._place_cost(rec, others)
            k = int(np.argmin(cost)) if len(cost) else -1
            self._nn[idx] = (float(cost[k]), others[k].index) if k >= 0 else (np.inf, -1)
        logger.debug("keyframe %d forgotten by the loop detector (max_keyframes=%d)", victim, self.config.max_keyframes)

    def candidates(self, current: KeyframeRecord, T_world_kf_estimates: dict[int, np.ndarray]) -> list[tuple[int, float]]:
        """Candidate keyframes for ``current``: frame gap, pose-proximity and appearance gates.

        Args:
            current: The current keyframe.
            T_world_kf_estimates: Current estimates ``{index: T_world_kf (4, 4)}``; must hold ``current.index``
                when a pose gate is enabled; stored keyframes without an estimate are skipped then.

        Returns:
            ``[(index, appearance_score), ...]``, best score first, at most ``max_candidates``.

        Raises:
            ValueError: If a needed estimate is missing or not a finite (4, 4) matrix.
        """
        cfg = self.config
        gated = cfg.max_distance_m > 0 or cfg.max_angle_deg > 0
        T_w_cur = None
        if gated:
            if current.index not in T_world_kf_estimates:
                raise ValueError(f"T_world_kf_estimates has no estimate for the current keyframe {current.index}")
            T_w_cur = _check_pose(f"estimate {current.index}", T_world_kf_estimates[current.index])
        old_idx = [idx for idx in self._keyframes if current.index - idx >= cfg.min_frame_gap]
        near: list[tuple[float, int]] = []  # (pose distance, index) of the keyframes passing the pose gate
        if T_w_cur is None:
            near = [(0.0, idx) for idx in old_idx]
        else:
            missing = [idx for idx in old_idx if idx not in T_world_kf_estimates]
            for idx in missing:
                logger.debug("loop %d-%d rejected: no pose estimate for %d", idx, current.index, idx)
            have = [idx for idx in old_idx if idx in T_world_kf_estimates]
            if have:
                try:
                    T_old = np.stack([np.asarray(T_world_kf_estimates[idx], dtype=np.float64) for idx in have])
                except ValueError:
                    T_old = np.zeros((0, 4, 4))
                if T_old.shape != (len(have), 4, 4) or not np.all(np.isfinite(T_old)):
                    for idx in have:  # name the bad one
                        _check_pose(f"estimate {idx}", T_world_kf_estimates[idx])
                # Relative pose inv(T_old) @ T_cur, vectorised: distance of the centres, angle of R_old^T R_cur.
                dist = np.linalg.norm(T_old[:, :3, 3] - T_w_cur[:3, 3], axis=1)
                R_rel = np.einsum("nji,jk->nik", T_old[:, :3, :3], T_w_cur[:3, :3])
                cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
                ang = np.degrees(np.arccos(cos))
                ok = np.ones(len(have), dtype=bool)
                if cfg.max_distance_m > 0:
                    ok &= dist <= cfg.max_distance_m
                if cfg.max_angle_deg > 0:
                    ok &= ang <= cfg.max_angle_deg
                for k in np.flatnonzero(~ok):
                    logger.debug("loop %d-%d rejected by the pose gate: estimated %.2f m, %.1f deg", have[k],
                                 current.index, dist[k], ang[k])  # fmt: skip
                near = sorted((float(dist[k] + ang[k] / 45.0), have[k]) for k in np.flatnonzero(ok))
        if cfg.max_appearance_checks > 0 and len(near) > cfg.max_appearance_checks:
            logger.debug("loop candidates of %d: %d pass the pose gate, the nearest %d are scored", current.index,
                         len(near), cfg.max_appearance_checks)  # fmt: skip
            near = near[: cfg.max_appearance_checks]
        scored: list[tuple[int, float]] = []
        for _, idx in near:
            old = self._keyframes[idx]
            score = appearance_score(old, current, cfg.ratio_test)
            if score < cfg.min_appearance_score:
                logger.debug("loop %d-%d rejected: appearance score %.3f < %.3f", idx, current.index, score,
                             cfg.min_appearance_score)  # fmt: skip
                continue
            scored.append((idx, score))
        scored.sort(key=lambda s: (-s[1], s[0]))
        for idx, score in scored[cfg.max_candidates :]:
            logger.debug("loop %d-%d rejected: beyond max_candidates (score %.3f)", idx, current.index, score)
        return scored[: cfg.max_candidates]

    def detect(self, current: KeyframeRecord, T_world_kf_estimates: dict[int, np.ndarray]) -> list[LoopClosure]:
        """Find verified, plausible loop closures between ``current`` and older stored keyframes.

        Args:
            current: The current keyframe (normally the record `add_keyframe` just returned).
            T_world_kf_estimates: Current pose estimates ``{frame index: T_world_kf (4, 4)}`` (e.g. from the
                pose graph), used by the proximity gate and the jump check.

        Returns:
            Accepted closures (``i`` = older, ``j`` = ``current.index``), best appearance first; empty when
            ``config.enabled`` is False.

        Raises:
            ValueError: If ``current`` is not a `KeyframeRecord`, or a needed estimate is missing / malformed.
        """
        if not isinstance(current, KeyframeRecord):
            raise ValueError(f"current must be a KeyframeRecord, got {type(current).__name__}")
        if not isinstance(T_world_kf_estimates, dict):
            raise ValueError(f"T_world_kf_estimates must be a dict, got {type(T_world_kf_estimates).__name__}")
        cfg = self.config
        if not cfg.enabled:
            return []
        jump_check = cfg.max_translation_jump_m > 0 or cfg.max_rotation_jump_deg > 0
        if jump_check and current.index not in T_world_kf_estimates:
            raise ValueError(f"T_world_kf_estimates has no estimate for the current keyframe {current.index}")
        accepted: list[LoopClosure] = []
        for idx, _score in self.candidates(current, T_world_kf_estimates):
            lc, reason = verify_pair(self._keyframes[idx], current, cfg)
            if lc is None:
                logger.debug("loop %d-%d rejected: %s", idx, current.index, reason)
                continue
            if jump_check:
                if idx not in T_world_kf_estimates:
                    logger.debug("loop %d-%d rejected: no pose estimate for %d", idx, current.index, idx)
                    continue
                T_est = se3_inv(_check_pose(f"estimate {idx}", T_world_kf_estimates[idx])) @ _check_pose(
                    f"estimate {current.index}", T_world_kf_estimates[current.index]
                )
                D = se3_inv(T_est) @ lc.T_i_j
                dt = float(np.linalg.norm(lc.T_i_j[:3, 3] - T_est[:3, 3]))
                dr = rotation_angle_deg(D[:3, :3])
                if cfg.max_translation_jump_m > 0 and dt > cfg.max_translation_jump_m:
                    logger.debug("loop %d-%d rejected: translation jump %.3f m > %.3f m", idx, current.index, dt,
                                 cfg.max_translation_jump_m)  # fmt: skip
                    continue
                if cfg.max_rotation_jump_deg > 0 and dr > cfg.max_rotation_jump_deg:
                    logger.debug("loop %d-%d rejected: rotation jump %.2f deg > %.2f deg", idx, current.index, dr,
                                 cfg.max_rotation_jump_deg)  # fmt: skip
                    continue
            logger.info(
                "loop closure %d-%d accepted: %d inliers (%.0f %%), rms %.2f px, appearance %.3f",
                lc.i, lc.j, lc.n_inliers, 100.0 * lc.inlier_ratio, lc.rms_reproj_px, lc.appearance_score,
            )  # fmt: skip
            accepted.append(lc)
        return accepted
