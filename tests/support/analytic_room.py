"""The analytic scene of the keyframe-model tests (not a test module: `pythonpath` in pyproject.toml makes it
importable from every test).

The camera looks into the corner of a closed room (x in [-1.2, 1.0], y in [-0.9, 0.8], z in [-0.3, 2.2] m, world
frame) with a 0.4 m cube inside, so several non-parallel planes constrain all six degrees of freedom of
point-to-plane ICP. Depth is exact z-depth (0.71 to 2.38 m) at 160x120 pixels, fx = fy = 140, cx = 80, cy = 60;
pixel (u, v) looks along [(u - cx) / fx, (v - cy) / fy, 1].
"""

from __future__ import annotations

import numpy as np

from cemslam.geometry.lie import rotation_angle_deg, se3_exp, se3_inv

W, H = 160, 120
K = np.array([140.0, 140.0, 80.0, 60.0])
ROOM = (np.array([-1.2, -0.9, -0.3]), np.array([1.0, 0.8, 2.2]))
CUBE = (np.array([0.05, 0.0, 1.05]), np.array([0.45, 0.4, 1.45]))
T_TRUE = se3_exp(np.array([0.1, 0.05, 0.2, 0.15, -0.3, 0.1]))  # not identity: ~19 deg, 23 cm
# 1.5 cm and 1 degree off, in the camera frame.
PERTURB = se3_exp(np.array([0.009, -0.012, 0.0, 0.0, 0.0, np.radians(1.0)]))


def depth(T_world_cam: np.ndarray, cube: bool = True) -> np.ndarray:
    """(H, W) float32 exact z-depth of the room (and the cube) seen from ``T_world_cam``, metres."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones((H, W))], -1)  # z = 1: ray length = z-depth
    d = rays @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = ROOM
        t = np.min(np.where(d > 0, (hi - o) / d, (lo - o) / d), -1)  # exit of the room from inside
        if cube:
            t1, t2 = (CUBE[0] - o) / d, (CUBE[1] - o) / d
            t_in, t_out = np.max(np.minimum(t1, t2), -1), np.min(np.maximum(t1, t2), -1)
            t = np.where((t_in <= t_out) & (t_in > 0), np.minimum(t, t_in), t)
    return t.astype(np.float32)


def pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ``inv(T_a) @ T_b``."""
    D = se3_inv(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])
