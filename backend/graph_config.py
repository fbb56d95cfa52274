"""Settings of the pose graph (`cemslam.backend.pose_graph.PoseGraph`): robust kernel, solvers, priors, floors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_ROBUST_KERNELS = ("huber", "cauchy", "none")


@dataclass
class PoseGraphConfig:
    """Settings of `PoseGraph`.

    Attributes:
        robust_kernel: M-estimator wrapped around between-factors added with ``robust=True``:
            ``"huber"``, ``"cauchy"`` or ``"none"`` (plain Gaussian). Priors are never robust.
        robust_k: Kernel threshold on the *whitened* error (Mahalanobis units, i.e. sigmas);
            1.345 gives Huber 95 % efficiency under Gaussian noise.
        prior_sigma_rot_rad: Default standard deviation (radians) of each rotation component of a
            prior when `PoseGraph.add_prior` gets no covariance.
        prior_sigma_trans_m: Default standard deviation (metres) of each translation component of
            such a prior.
        max_iterations: Maximum number of Levenberg-Marquardt iterations.
        relative_error_tol: LM stops when the relative decrease of the error falls below this.
        absolute_error_tol: LM stops when the absolute decrease of the error falls below this.
        min_sigma: Covariance floor: every covariance is symmetrised and its eigenvalues clipped to
            at least ``min_sigma**2``, so a near-singular front-end covariance can't make the
            information matrix infinite and break the solver. Same units as the sigmas (m / rad).
    """

    robust_kernel: str = "huber"
    robust_k: float = 1.345
    incremental: bool = True
    """Run ISAM2 during the run (at every keyframe) so keyframe poses are re-anchored on the current optimum."""
    final_batch: bool = True
    """Finish with a batch Levenberg-Marquardt over the full graph (else the ISAM2 estimate is final)."""
    marginalize_frames: bool = True
    """Only keyframes (`PoseGraph.add_keyframe`) are graph variables; the frames between two keyframes are
    marginalised into one factor between them and recovered after the optimisation (bounded memory per
    frame, see the module docstring). False: every pose is a variable of the graph and of ISAM2."""
    prior_sigma_rot_rad: float = 1e-4
    prior_sigma_trans_m: float = 1e-4
    max_iterations: int = 100
    relative_error_tol: float = 1e-6
    absolute_error_tol: float = 1e-9
    min_sigma: float = 1e-5

    def __post_init__(self) -> None:
        """Validate the settings.

        Raises:
            ValueError: If a value is of the wrong kind, non-finite or out of range.
        """
        if self.robust_kernel not in _ROBUST_KERNELS:
            raise ValueError(f"robust_kernel must be one of {_ROBUST_KERNELS}, got {self.robust_kernel!r}")
        for name in ("robust_k", "prior_sigma_rot_rad", "prior_sigma_trans_m", "min_sigma"):
            _check_positive_float(name, getattr(self, name))
        for name in ("relative_error_tol", "absolute_error_tol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        if (
            isinstance(self.max_iterations, bool)
            or not isinstance(self.max_iterations, (int, np.integer))
            or self.max_iterations < 1
        ):
            raise ValueError(f"max_iterations must be an integer >= 1, got {self.max_iterations!r}")


def _check_positive_float(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
