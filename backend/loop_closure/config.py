"""Settings of loop-closure detection (`LoopClosureDetector`) and verification (`verify_pair`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar

from cemslam.validation import Choice, Range, validate

_COVARIANCE_MODES = ("pnp", "fixed")

_Gate = Annotated[float, Range(ge=0, finite=True)]
"""A gate or threshold that may be 0: a finite number >= 0."""
_Positive = Annotated[float, Range(gt=0, finite=True)]
"""A threshold or standard deviation: a finite number > 0."""
_Fraction = Annotated[float, Range(ge=0, le=1)]
"""A fraction in [0, 1]."""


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
        depth_min_m: Old-keyframe depths below this are ignored, metres.
        depth_max_m: Old-keyframe depths above this are ignored, metres.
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
        min_frames_between_searches: A keyframe fewer than this many frames after the last keyframe that searched
            looks for none (it is still stored): when the camera turns fast, keyframes come every few frames and a
            search each would take longer than the frames between them. Searches after a tracking gap
            (``relocalize_keyframes``) always run. 0 searches at every keyframe. Measured effect:
            docs/tuning/backend.md.
        relocalize_keyframes: After a tracking gap, the first this many keyframes (fewer once one closes a loop)
            are matched against the last keyframes before the gap, whatever the frame gap and the estimated pose
            (which is a guess across a gap): the way back to the map. 0: no such search.
    """

    RENAMED_KEYS: ClassVar[dict[str, str]] = {"min_depth_m": "depth_min_m", "max_depth_m": "depth_max_m"}
    """Old key -> new key (`cemslam.renamed_keys`): one spelling of the depth limits."""

    enabled: bool = True
    n_features: Annotated[int, Range(ge=10)] = 1000
    min_frame_gap: Annotated[int, Range(ge=1)] = 30
    max_distance_m: _Gate = 1.0
    max_angle_deg: _Gate = 45.0
    ratio_test: Annotated[float, Range(gt=0, le=1)] = 0.8
    min_appearance_score: _Fraction = 0.08
    max_candidates: Annotated[int, Range(ge=1)] = 3
    min_inliers: Annotated[int, Range(ge=6)] = 40
    min_inlier_ratio: _Fraction = 0.2
    ransac_reproj_px: _Positive = 3.0
    ransac_iterations: Annotated[int, Range(ge=1)] = 200
    ransac_confidence: Annotated[float, Range(gt=0, lt=1)] = 0.999
    depth_min_m: _Gate = 0.1
    depth_max_m: _Positive = 8.0
    max_depth_jump_rel: _Gate = 0.05
    max_translation_jump_m: _Gate = 0.5
    max_rotation_jump_deg: _Gate = 20.0
    covariance: Annotated[str, Choice(*_COVARIANCE_MODES)] = "pnp"
    min_reproj_sigma_px: _Positive = 0.3
    cov_inflation: Annotated[float, Range(ge=1, finite=True)] = 4.0
    cov_sigma_trans_m: _Positive = 0.02
    cov_sigma_rot_rad: _Positive = 0.01
    max_appearance_checks: Annotated[int, Range(ge=0)] = 20
    keep_images: Annotated[int, Range(ge=0)] = 20
    max_keyframes: Annotated[int, Range(ge=0)] = 500
    min_keyframes_between_closures: Annotated[int, Range(ge=0)] = 3
    min_frames_between_searches: Annotated[int, Range(ge=0)] = 6
    relocalize_keyframes: Annotated[int, Range(ge=0)] = 5

    def __post_init__(self) -> None:
        validate(self, "loops")
        if self.depth_max_m <= self.depth_min_m:
            raise ValueError(f"loops.depth_max_m ({self.depth_max_m}) must exceed loops.depth_min_m ({self.depth_min_m})")
