"""SE(3)/SO(3) in numpy (float64): exp/log maps, quaternions, inverses.

Conventions:
  * Poses are 4x4 homogeneous matrices named by frames: ``T_world_cam`` maps camera points to world
    points (``p_world = T_world_cam @ p_cam``), so ``T_a_c = T_a_b @ T_b_c``.
  * Twists inside cemslam are ordered ``[v, omega]`` (translation first, as the paper's ``[tau; omega]``).
    GTSAM orders its Pose3 tangent ``[omega, v]``; convert only with `twist_to_gtsam_order` /
    `cov_to_gtsam_order` at that boundary.
  * Quaternions follow the TUM file order ``quat_xyzw``.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-10


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector: ``hat(w) @ x == cross(w, x)``."""
    w = np.asarray(w, dtype=np.float64)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix ``exp(hat(w))`` for an axis-angle vector ``w`` (3,), radians (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    K = hat(w)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,), radians, of a rotation matrix (3, 3); inverse of `so3_exp`."""
    R = np.asarray(R, dtype=np.float64)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    sin_theta = 0.5 * float(np.linalg.norm(vee))
    # atan2 keeps full precision near 0 and near pi, where arccos alone loses it.
    theta = float(np.arctan2(sin_theta, cos_theta))
    if theta < 1e-8:
        return 0.5 * vee
    if np.pi - theta < 1e-3:
        # Near pi, sin(theta) is tiny: the axis from the diagonal, a_i^2 = (R_ii - cos) / (1 - cos).
        axis = np.sqrt(np.clip((np.diag(R) - cos_theta) / (1.0 - cos_theta), 0.0, None))
        k = int(np.argmax(axis))
        # Signs relative to the largest component from the symmetric part: R_ki + R_ik = 2 (1 - cos) a_k a_i.
        for i in range(3):
            if i != k:
                axis[i] = np.copysign(axis[i], R[k, i] + R[i, k])
        if np.dot(axis, vee) < 0:
            axis = -axis
        return theta * axis / np.linalg.norm(axis)
    return theta / (2.0 * sin_theta) * vee


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    K = hat(w)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (
        np.eye(3)
        + (1.0 - np.cos(theta)) / theta**2 * K
        + (theta - np.sin(theta)) / theta**3 * K @ K
    )


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 transform ``exp(xi)`` for a twist ``xi = [v, omega]`` (6,), (metres, radians)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    v, w = xi[:3], xi[3:]
    T = np.eye(4)
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = _left_jacobian(w) @ v
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist ``[v, omega]`` (6,) of a 4x4 transform; inverse of `se3_exp`."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[:3, :3])
    v = np.linalg.solve(_left_jacobian(w), T[:3, 3])
    return np.concatenate([v, w])


def se3_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (uses R^T, not a general inverse)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a rigid (4, 4) transform for twists ordered ``[v, omega]``:
    ``T exp(xi) T^-1 = exp(Ad(T) xi)``."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = hat(t) @ R
    A[3:, 3:] = R
    return A


def check_pose(name: str, T: object, tol: float = 1e-5) -> np.ndarray:
    """Validate a rigid (4, 4) transform (translation in metres) at a public boundary.

    Args:
        name: Name of the argument, used in the error messages (e.g. ``"T_world_cam"``).
        T: The (4, 4) transform (anything `numpy.asarray` accepts).
        tol: Largest accepted ``|R^T R - I|`` and ``|bottom row - [0, 0, 0, 1]|`` (element-wise).

    Returns:
        ``T`` as a float64 (4, 4) array: the input itself when it already is one (copy before modifying it).

    Raises:
        ValueError: If ``T`` is not (4, 4), has non-finite values, its bottom row is not ``[0, 0, 0, 1]``
            or its rotation block is not a proper rotation (orthonormal, det +1), each within ``tol``.
    """
    A = np.asarray(T, dtype=np.float64)
    if A.shape != (4, 4):
        raise ValueError(f"{name} must be a finite (4, 4) transform, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{name} must be a finite (4, 4) transform, got shape {A.shape}; it contains non-finite values")
    if np.max(np.abs(A[3] - np.array([0.0, 0.0, 0.0, 1.0]))) > tol:
        raise ValueError(f"{name} bottom row must be [0, 0, 0, 1], got {A[3]}")
    R = A[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > tol or np.linalg.det(R) <= 0:
        raise ValueError(f"{name} rotation block is not a proper rotation (orthonormal, det +1)")
    return A


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a rotation (3, 3) and a translation (3,), metres."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) from a quaternion ``quat_xyzw`` (4,); normalises it first."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if n < _EPS:
        raise ValueError("quaternion has zero norm")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``quat_xyzw`` (4,) with ``w >= 0`` of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a rotation matrix (3, 3), degrees, in [0, 180]."""
    c = np.clip((np.trace(np.asarray(R)) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def twist_to_gtsam_order(xi_v_omega: np.ndarray) -> np.ndarray:
    """Reorder a twist ``[v, omega]`` (6,) to GTSAM's Pose3 tangent order ``[omega, v]``."""
    xi = np.asarray(xi_v_omega, dtype=np.float64).reshape(6)
    return np.concatenate([xi[3:], xi[:3]])


def cov_to_gtsam_order(cov_v_omega: np.ndarray) -> np.ndarray:
    """Reorder a 6x6 covariance from ``[v, omega]`` to GTSAM's ``[omega, v]``: ``P C P^T``."""
    cov = np.asarray(cov_v_omega, dtype=np.float64)
    if cov.shape != (6, 6):
        raise ValueError(f"covariance must be (6, 6), got {cov.shape}")
    perm = np.array([3, 4, 5, 0, 1, 2])
    return cov[np.ix_(perm, perm)]
