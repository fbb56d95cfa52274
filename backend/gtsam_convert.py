"""The boundary between numpy and GTSAM for the pose graph: poses, covariances, noise models, LM settings.

Conventions (see `cemslam.geometry.lie`): poses are numpy float64 (4, 4) rigid transforms (metres, radians);
covariances are (6, 6) over a *right* perturbation with the twist ordered ``[v, omega]`` (cemslam order).
GTSAM orders the Pose3 tangent ``[omega, v]``: the reordering happens only here, with `cov_to_gtsam_order`.
`gtsam.Pose3` objects never leave the back end's pose graph modules.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from cemslam.geometry.lie import check_pose, cov_to_gtsam_order

logger = logging.getLogger(__name__)

_SYM_TOL = 1e-9  # relative asymmetry accepted in a covariance


def rigid_transform(name: str, T: np.ndarray) -> np.ndarray:
    """Validate a rigid (4, 4) transform (`check_pose`) and return a float64 copy with an exactly orthonormal R.

    Raises:
        ValueError: If ``T`` is not a finite rigid (4, 4) transform (see `check_pose`).
    """
    T = check_pose(name, T)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def to_pose3(T: np.ndarray) -> gtsam.Pose3:
    """GTSAM pose of a (4, 4) rigid transform (metres)."""
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(*T[:3, 3]))


def from_pose3(pose: gtsam.Pose3) -> np.ndarray:
    """(4, 4) float64 transform of a GTSAM pose."""
    return np.array(pose.matrix(), dtype=np.float64)


def floored_covariance(cov_v_omega: np.ndarray, min_sigma: float, name: str) -> np.ndarray:
    """The validated, symmetrised (6, 6) [v, omega] covariance with its eigenvalues floored at ``min_sigma**2``.

    Args:
        cov_v_omega: (6, 6) covariance, m^2 / rad^2 blocks.
        min_sigma: Floor of the standard deviation along every eigenvector (m / rad).
        name: Name of the argument, for the error messages.

    Returns:
        (6, 6) float64 exactly symmetric covariance.

    Raises:
        ValueError: If it is not (6, 6), not finite, not symmetric or not positive semi-definite.
    """
    cov = np.asarray(cov_v_omega, dtype=np.float64)
    if cov.shape != (6, 6):
        raise ValueError(f"{name} must be (6, 6), got shape {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError(f"{name} contains non-finite values")
    scale = max(float(np.max(np.abs(cov))), 1e-300)
    if np.max(np.abs(cov - cov.T)) > _SYM_TOL * scale:
        raise ValueError(f"{name} is not symmetric")
    cov = 0.5 * (cov + cov.T)
    eigval, eigvec = np.linalg.eigh(cov)
    if eigval[0] < -_SYM_TOL * scale:
        raise ValueError(f"{name} is not positive semi-definite (min eigenvalue {eigval[0]:.3g})")
    floor = min_sigma**2
    if eigval[0] < floor:
        logger.debug("%s: eigenvalues floored to %.3g (min was %.3g)", name, floor, eigval[0])
    eigval = np.maximum(eigval, floor)
    cov = (eigvec * eigval) @ eigvec.T
    return 0.5 * (cov + cov.T)


def noise_model(cov_v_omega: np.ndarray, robust: bool, kernel: str, k: float) -> gtsam.noiseModel.Base:
    """GTSAM Gaussian noise model of a covariance already passed through `floored_covariance`.

    Args:
        cov_v_omega: (6, 6) [v, omega] covariance (reordered to GTSAM's [omega, v] here).
        robust: Wrap the Gaussian in the M-estimator ``kernel`` (no effect with ``"none"``).
        kernel: ``"huber"``, ``"cauchy"`` or ``"none"`` (`PoseGraphConfig.robust_kernel`).
        k: Kernel threshold on the whitened error (sigmas).
    """
    base = gtsam.noiseModel.Gaussian.Covariance(cov_to_gtsam_order(cov_v_omega))
    if not robust or kernel == "none":
        return base
    k = float(k)
    if kernel == "huber":
        estimator = gtsam.noiseModel.mEstimator.Huber.Create(k)
    else:
        estimator = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    return gtsam.noiseModel.Robust.Create(estimator, base)


def lm_params(max_iterations: int, relative_error_tol: float, absolute_error_tol: float
              ) -> gtsam.LevenbergMarquardtParams:
    """Levenberg-Marquardt settings: iteration cap and the relative / absolute error-decrease stops."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    params.setRelativeErrorTol(float(relative_error_tol))
    params.setAbsoluteErrorTol(float(absolute_error_tol))
    return params
