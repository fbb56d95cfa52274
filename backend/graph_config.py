"""Settings of the pose graph (`cemslam.backend.pose_graph.PoseGraph`): robust kernel, solvers, priors, floors."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from cemslam.validation import Choice, Range, validate

_ROBUST_KERNELS = ("huber", "cauchy", "none")

_Positive = Annotated[float, Range(gt=0, finite=True)]
"""A threshold or standard deviation: a finite number > 0."""
_Tolerance = Annotated[float, Range(ge=0, finite=True)]
"""A stopping tolerance: a finite number >= 0."""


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

    robust_kernel: Annotated[str, Choice(*_ROBUST_KERNELS)] = "huber"
    robust_k: _Positive = 1.345
    incremental: bool = True
    """Run ISAM2 during the run (at every keyframe) so keyframe poses are re-anchored on the current optimum."""
    incremental_window: Annotated[int, Range(ge=0)] = 200
    """The most keyframes ISAM2 holds (0: all of them). Beyond it ISAM2 keeps the newest half, the older
    keyframes keep their estimates, and a loop closure to one of them solves the full graph once
    (`cemslam.backend.incremental`): the memory of a long run stays bounded."""
    final_batch: bool = True
    """Finish with a batch Levenberg-Marquardt over the full graph (else the ISAM2 estimate is final)."""
    marginalize_frames: bool = True
    """Only keyframes (`PoseGraph.add_keyframe`) are graph variables; the frames between two keyframes are
    marginalised into one factor between them and recovered after the optimisation (bounded memory per
    frame, see the module docstring). False: every pose is a variable of the graph and of ISAM2."""
    prior_sigma_rot_rad: _Positive = 1e-4
    prior_sigma_trans_m: _Positive = 1e-4
    max_iterations: Annotated[int, Range(ge=1)] = 100
    relative_error_tol: _Tolerance = 1e-6
    absolute_error_tol: _Tolerance = 1e-9
    min_sigma: _Positive = 1e-5

    def __post_init__(self) -> None:
        validate(self, "backend")
