"""Settings of loop-closure detection (`LoopClosureDetector`) and verification (`verify_pair`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
            few features and crowd better candidates out of ``max_candidates``). Why this score and not a
            bag-of-words one, and the measured scores behind the default: docs/tuning/backend.md.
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
            errors. Measured effect: docs/tuning/backend.md.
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
            fill-in to ISAM2 and a verification to the frame's latency. Measured effect: docs/tuning/backend.md.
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
