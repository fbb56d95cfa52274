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

from cemslam.backend.loop_closure.config import LoopClosureConfig
from cemslam.backend.loop_closure.database import LoopClosureDetector
from cemslam.backend.loop_closure.matching import KeyframeRecord, appearance_score, make_keyframe
from cemslam.backend.loop_closure.pnp import LoopClosure, verify_pair

__all__ = [
    "KeyframeRecord",
    "LoopClosure",
    "LoopClosureConfig",
    "LoopClosureDetector",
    "appearance_score",
    "make_keyframe",
    "verify_pair",
]
