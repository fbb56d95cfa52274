"""GTSAM pose graph over camera poses: priors, relative-motion factors, LM optimisation, marginals.

Conventions (see `cemslam.geometry.lie`):
  * Every pose in and out is a numpy float64 (4, 4) rigid transform. ``T_world_cam`` maps camera
    points to world points; ``T_i_j`` maps frame-j points into frame i, so ``T_world_j =
    T_world_i @ T_i_j``. Translations are in metres, rotations in radians.
  * Covariances passed in and returned are (6, 6) over a *right* perturbation with the twist ordered
    ``[v, omega]`` (cemslam order): ``T_true = T_est @ se3_exp(delta)``, ``delta ~ N(0, cov_v_omega)``.
    This is GTSAM's own convention for Pose3 (``retract`` is ``T @ Expmap(xi)``), except that GTSAM
    orders the tangent ``[omega, v]``; the reordering is done only with `cov_to_gtsam_order`.
  * `gtsam.Pose3` objects never leave this module.

Memory on long runs (``marginalize_frames``, the default): only keyframes are variables of the graph and of
ISAM2. The poses added between two keyframes and their factors form a *segment*; when the later keyframe
is declared (`PoseGraph.add_keyframe`) the segment is solved with the earlier keyframe fixed and replaced by
one factor between the two keyframes (the segment's relative pose and its marginal covariance: exact for
the linearised segment, whose inner poses have factors only inside it). The segment's measurements are kept
in compact arrays (a few hundred bytes per frame, against ~19 KB per frame for a pose with its factors in
GTSAM and ISAM2), and after the optimisation each segment is re-solved with both keyframes fixed at their
optimised poses, which gives every frame's pose.
"""

from __future__ import annotations

import bisect
import logging
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cemslam.geometry.lie import cov_to_gtsam_order

logger = logging.getLogger(__name__)

_ROBUST_KERNELS = ("huber", "cauchy", "none")
_RIGID_TOL = 1e-5  # max |R^T R - I| and |bottom row - [0 0 0 1]| accepted for a "rigid" 4x4
_SYM_TOL = 1e-9  # relative asymmetry accepted in a covariance
_PRIOR_KIND = "prior"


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


def _check_index(name: str, idx: object) -> int:
    if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {idx!r}")
    if idx < 0:
        raise ValueError(f"{name} must be >= 0, got {idx}")
    return int(idx)


def _check_transform(name: str, T: np.ndarray) -> np.ndarray:
    """Validate a rigid (4, 4) transform and return it as float64 with an exactly orthonormal R."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains non-finite values")
    if np.max(np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0]))) > _RIGID_TOL:
        raise ValueError(f"{name} bottom row must be [0, 0, 0, 1], got {T[3]}")
    R = T[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > _RIGID_TOL or np.linalg.det(R) <= 0:
        raise ValueError(f"{name} rotation block is not a proper rotation (orthonormal, det +1)")
    U, _, Vt = np.linalg.svd(R)
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def _to_pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(*T[:3, 3]))


def _from_pose3(pose: gtsam.Pose3) -> np.ndarray:
    return np.array(pose.matrix(), dtype=np.float64)


class PoseGraph:
    """Pose graph of camera poses ``T_world_cam`` indexed by non-negative integers.

    Poses are GTSAM variables ``X(idx)``. Factors are priors (absolute poses) and between-factors
    (relative motions ``T_i_j``), each with a (6, 6) covariance in cemslam ``[v, omega]`` order over
    a right perturbation. Every connected component of the graph needs at least one prior to fix
    the gauge.

    Attributes:
        config: The settings.
        last_stats: Statistics of the last `optimize` call (empty before): ``initial_error`` and
            ``final_error`` (GTSAM graph error, 0.5 * sum of squared whitened residuals, robustified),
            ``iterations`` (LM iterations), ``n_factors`` (dict kind -> count, priors under
            ``"prior"``), ``n_poses``.
    """

    def __init__(self, config: PoseGraphConfig | None = None) -> None:
        """Create an empty graph.

        Args:
            config: Settings; `PoseGraphConfig` defaults when None.
        """
        if config is None:
            config = PoseGraphConfig()
        if not isinstance(config, PoseGraphConfig):
            raise ValueError(f"config must be a PoseGraphConfig, got {type(config).__name__}")
        self.config = config
        self.last_stats: dict[str, object] = {}
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()
        self._indices = _IndexSet()
        self._kind_counts: Counter[str] = Counter()
        self._edges: list[tuple[int, int]] = []
        self._priored: set[int] = set()
        self._result: gtsam.Values | None = None  # last optimised values; None once the graph changes
        # ISAM2 sees only the factors and values added since its last update (GTSAM's incremental API);
        # the full graph above is kept for batch LM and marginals.
        self._isam: gtsam.ISAM2 | None = None
        self._isam_released = False  # `release_incremental` was called: nothing is queued for ISAM2 any more
        self._released = False  # `release` was called: the graph is gone
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._default_prior_cov = np.diag([config.prior_sigma_trans_m**2] * 3 + [config.prior_sigma_rot_rad**2] * 3)
        # Frame marginalisation (``marginalize_frames``): graph variables, poses and factors of the open
        # segment, and the closed segments kept for recovering their frames' poses.
        self._kept: set[int] = set()
        self._pending: dict[int, np.ndarray] = {}
        self._pending_factors: list[_Measurement] = []
        self._segments = _SegmentStore()
        self._marginals: gtsam.Marginals | None = None

    # ------------------------------------------------------------------ building

    def add_pose(self, idx: int, T_world_cam_init: np.ndarray) -> None:
        """Add pose variable ``idx`` with its initial estimate.

        Args:
            idx: Pose index, integer >= 0, unique in the graph.
            T_world_cam_init: (4, 4) float64 initial ``T_world_cam`` (camera -> world, metres).

        Raises:
            ValueError: If ``idx`` is invalid or already present, or the transform is not a finite
                rigid (4, 4) matrix.
        """
        self._check_not_released()
        idx = _check_index("idx", idx)
        if idx in self._indices:
            raise ValueError(f"pose {idx} already exists")
        T = _check_transform("T_world_cam_init", T_world_cam_init)
        self._indices.add(idx)
        self._result = None
        if self.config.marginalize_frames:
            self._pending[idx] = T
        else:
            self._keep(idx, T)

    def add_prior(self, idx: int, T_world_cam: np.ndarray, cov_v_omega: np.ndarray | None = None) -> None:
        """Add an absolute (non-robust) prior on pose ``idx``.

        Args:
            idx: Index of an existing pose.
            T_world_cam: (4, 4) float64 prior mean of ``T_world_cam`` (camera -> world, metres).
            cov_v_omega: (6, 6) covariance of the right perturbation ``delta`` in
                ``T_true = T_world_cam @ se3_exp(delta)``, ``delta = [v (m), omega (rad)]``. None uses
                ``diag(prior_sigma_trans_m**2 * 3, prior_sigma_rot_rad**2 * 3)`` from the config.

        Raises:
            ValueError: On an unknown pose, a non-rigid/non-finite transform or a bad covariance.
        """
        idx = self._check_known("idx", idx)
        T = _check_transform("T_world_cam", T_world_cam)
        if idx in self._pending:
            self.add_keyframe(idx)  # a pose with a prior is always a graph variable
        cov = self._default_prior_cov if cov_v_omega is None else cov_v_omega
        noise = self._noise_model(cov, robust=False, name="cov_v_omega")
        factor = gtsam.PriorFactorPose3(X(idx), _to_pose3(T), noise)
        self._graph.add(factor)
        if not self._isam_released:
            self._new_graph.add(factor)
        self._kind_counts[_PRIOR_KIND] += 1
        self._priored.add(idx)
        self._result = None

    def add_between(
        self,
        i: int,
        j: int,
        T_i_j: np.ndarray,
        cov_v_omega: np.ndarray,
        robust: bool = True,
        kind: str = "odometry",
    ) -> None:
        """Add a relative-motion factor between poses ``i`` and ``j``.

        The factor's residual is ``log(T_i_j^-1 @ T_world_i^-1 @ T_world_j)``.

        Args:
            i: Index of an existing pose (the reference frame).
            j: Index of another existing pose.
            T_i_j: (4, 4) float64 measured transform mapping frame-j points into frame i (metres).
            cov_v_omega: (6, 6) covariance of the right perturbation ``delta`` in
                ``T_i_j_true = T_i_j @ se3_exp(delta)``, ``delta = [v (m), omega (rad)]`` (cemslam
                order). Floored to ``min_sigma**2`` eigenvalues.
            robust: Wrap the noise model in the config's robust kernel (no effect with ``"none"``).
            kind: Free label counted in ``last_stats["n_factors"]`` (``"odometry"``, ``"keyframe"``,
                ``"loop"``, ...). ``"prior"`` is reserved.

        Raises:
            ValueError: On unknown or equal indices, a non-rigid/non-finite transform, a bad
                covariance or a bad ``kind``.
        """
        i = self._check_known("i", i)
        j = self._check_known("j", j)
        if i == j:
            raise ValueError(f"between-factor needs two different poses, got i == j == {i}")
        if not isinstance(kind, str) or not kind or kind == _PRIOR_KIND:
            raise ValueError(f"kind must be a non-empty string other than {_PRIOR_KIND!r}, got {kind!r}")
        if not isinstance(robust, (bool, np.bool_)):
            raise ValueError(f"robust must be a bool, got {robust!r}")
        T = _check_transform("T_i_j", T_i_j)
        cov = self._floored(cov_v_omega, name="cov_v_omega")
        self._kind_counts[kind] += 1
        self._result = None
        if i in self._pending or j in self._pending:
            self._pending_factors.append(_Measurement(i, j, T, cov, bool(robust)))
            return
        noise = self._noise_from_floored(cov, bool(robust))
        self._add_factor(gtsam.BetweenFactorPose3(X(i), X(j), _to_pose3(T), noise), (i, j))

    def add_keyframe(self, idx: int) -> None:
        """Declare pose ``idx`` a keyframe: a variable of the graph (and of ISAM2 at the next update).

        With ``marginalize_frames`` the poses added before ``idx`` since the previous keyframe (the open
        segment) are marginalised into one factor between that keyframe and ``idx`` (see the module
        docstring); without it, or when ``idx`` already is a variable, this does nothing. A segment that
        does not hang from exactly one earlier keyframe is not marginalised: its poses all become
        variables. Poses never covered by a keyframe become variables at the next `optimize` or
        `update_incremental` (so a graph built without `add_keyframe` behaves as with every pose a variable).

        Raises:
            ValueError: ``idx`` is not a pose of the graph.
        """
        idx = self._check_known("idx", idx)
        if idx not in self._pending:
            return
        seg_poses = sorted(p for p in self._pending if p <= idx)
        inside = set(seg_poses)
        factors = [f for f in self._pending_factors if f.i in inside or f.j in inside]
        rest = [f for f in self._pending_factors if not (f.i in inside or f.j in inside)]
        bases = {e for f in factors for e in (f.i, f.j) if e not in inside}
        self._result = None
        if len(bases) != 1 or not bases <= self._kept:
            self._promote(seg_poses, factors)
            self._pending_factors = rest
            return
        (base,) = bases
        T_world_base = _from_pose3(self._initial.atPose3(X(base)))
        T_base_world = se3_inv_np(T_world_base)
        init = {p: T_base_world @ self._pending[p] for p in seg_poses}
        if len(seg_poses) == 1 and len(factors) == 1 and factors[0].i == base:
            f = factors[0]  # one factor from the keyframe: nothing to marginalise
            T_rel, cov, local, robust = f.T, f.cov, {idx: f.T}, f.robust
        else:
            local, cov = self._solve_segment(base, init, factors, None, marginal_of=idx)
            T_rel, robust = local[idx], any(f.robust for f in factors)
        inner = [p for p in seg_poses if p != idx]
        if inner:
            self._segments.add(base, idx, inner, [local[p] for p in inner], factors)
        T_world_idx = self._pending[idx]  # the caller's initial estimate, as without marginalisation
        for p in seg_poses:
            del self._pending[p]
        self._pending_factors = rest
        self._keep(idx, T_world_idx)
        noise = self._noise_from_floored(self._floored(cov, name="segment covariance"), robust)
        self._add_factor(gtsam.BetweenFactorPose3(X(base), X(idx), _to_pose3(_check_transform("T", T_rel)), noise),
                         (base, idx))

    # ------------------------------------------------------------------ solving

    def optimize(self) -> dict[int, np.ndarray]:
        """Optimise all poses with Levenberg-Marquardt, starting from the initial estimates.

        Always starts from the values given to `add_pose` (not from a previous optimum). Fills
        `last_stats` and logs the errors and iteration count.

        Returns:
            Dict pose index -> optimised (4, 4) float64 ``T_world_cam``.

        Raises:
            ValueError: If the graph has no poses, or a connected component has no prior (gauge
                freedom).
        """
        self._check_not_released()
        if not self._indices:
            raise ValueError("the pose graph has no poses")
        self._promote_pending()
        self._check_gauge()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(self.config.max_iterations))
        params.setRelativeErrorTol(float(self.config.relative_error_tol))
        params.setAbsoluteErrorTol(float(self.config.absolute_error_tol))
        initial_error = float(self._graph.error(self._initial))
        optimizer = gtsam.LevenbergMarquardtOptimizer(self._graph, self._initial, params)
        result = optimizer.optimize()
        final_error = float(self._graph.error(result))
        iterations = int(optimizer.iterations())
        self.last_stats = {
            "initial_error": initial_error,
            "final_error": final_error,
            "iterations": iterations,
            "n_factors": dict(self._kind_counts),
            "n_poses": len(self._indices),
            "n_graph_poses": len(self._kept),
        }
        logger.info(
            "pose graph: %d poses, factors %s; LM error %.6g -> %.6g in %d iterations",
            len(self._indices),
            dict(self._kind_counts),
            initial_error,
            final_error,
            iterations,
        )
        if iterations >= self.config.max_iterations:
            logger.warning("pose graph: LM stopped at max_iterations=%d", self.config.max_iterations)
        self._result = result
        self._marginals = None
        kept = {idx: _from_pose3(result.atPose3(X(idx))) for idx in self._kept}
        return self._recover(kept)

    def update_incremental(self) -> int:
        """Feed the factors and poses added since the last call to ISAM2 (incremental smoothing).

        Each call passes only the new factors and values, as GTSAM's ISAM2 expects. The first call must
        include a prior (or GTSAM reports an indeterminant system).

        Returns:
            The number of new factors passed.

        Raises:
            RuntimeError: after `release_incremental`.
        """
        if self._isam_released:
            raise RuntimeError("the incremental solver was released (release_incremental)")
        self._promote_pending()
        n_new = int(self._new_graph.size())
        if n_new == 0 and self._new_values.size() == 0:
            return 0
        if self._isam is None:
            params = gtsam.ISAM2Params()
            # QR, not the default Cholesky: with a weak factor next to stiff ones (a tracking-loss bridge,
            # sigma ~0.5 m, beside front-end edges floored at min_sigma) Cholesky's Schur complements cancel
            # catastrophically and ISAM2 reports an indeterminate system; QR works on the square root.
            params.setFactorization("QR")
            params.setRelinearizeThreshold(0.01)
            params.relinearizeSkip = 1
            self._isam = gtsam.ISAM2(params)
        self._isam.update(self._new_graph, self._new_values)
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        return n_new

    def release(self) -> None:
        """Free everything but `last_stats` (factors, values, segments, solvers) once the results are read.

        Any later call that needs the graph (adding, optimising, marginals, estimates) raises RuntimeError.
        """
        self.release_incremental()
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()
        self._result = None
        self._marginals = None
        self._segments = _SegmentStore()
        self._pending = {}
        self._pending_factors = []
        self._edges = []
        self._kept = set()
        self._priored = set()
        self._indices = _IndexSet()
        self._released = True

    def release_incremental(self) -> None:
        """Free the incremental solver (ISAM2, ~6 KB per keyframe) once it is no longer needed.

        The batch `optimize` and `marginal_covariance` do not use it, so calling this before them lets their
        working memory reuse ISAM2's (10,000-frame synthetic run: 1,802 keyframes, ~9 MiB). Afterwards
        `update_incremental` raises RuntimeError and the ``incremental_*`` queries find nothing.
        """
        self._isam = None
        self._isam_released = True
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()

    def incremental_estimate(self) -> dict[int, np.ndarray]:
        """Current ISAM2 estimate of every pose passed to it so far (index -> (4, 4) ``T_world_cam``).

        Also fills `last_stats` (errors of the full graph at that estimate; ``iterations`` 0).
        """
        if self._isam is None:
            return {}
        est = self._isam.calculateEstimate()
        kept = {idx: _from_pose3(est.atPose3(X(idx))) for idx in self._kept if est.exists(X(idx))}
        complete = len(kept) == len(self._kept)
        self.last_stats = {
            "initial_error": float(self._graph.error(self._initial)),
            "final_error": float(self._graph.error(est)) if complete else float("nan"),
            "iterations": 0,
            "n_factors": dict(self._kind_counts),
            "n_poses": len(self._indices),
            "n_graph_poses": len(self._kept),
        }
        return self._recover(kept) if complete else kept

    def incremental_poses(self, indices: list[int] | set[int] | dict[int, object]) -> dict[int, np.ndarray]:
        """ISAM2 estimates of several poses from one ``calculateEstimate`` (index -> (4, 4) ``T_world_cam``).

        Poses not (yet) in the incremental solution are left out.
        """
        if self._isam is None:
            return {}
        est = self._isam.calculateEstimate()
        keys = np.asarray(est.keys(), dtype=np.uint64)
        if keys.size == 0:
            return {}
        M = np.asarray(gtsam.utilities.extractPose3(est))  # (n, 12): row-major R, then t; rows in key order
        pos = {int(k): r for r, k in enumerate(keys - np.uint64(X(0)))}
        out = {}
        for k in indices:
            r = pos.get(int(k))
            if r is not None:
                T = np.eye(4)
                T[:3, :3] = M[r, :9].reshape(3, 3)
                T[:3, 3] = M[r, 9:]
                out[int(k)] = T
        return out

    def incremental_pose(self, idx: int) -> np.ndarray:
        """ISAM2 estimate of one pose (cheaper than `incremental_estimate`).

        Raises:
            ValueError: ``idx`` has not been passed to ISAM2 yet.
        """
        idx = self._check_known("idx", idx)
        if self._isam is None or not self._isam.valueExists(X(idx)):
            raise ValueError(f"pose {idx} is not in the incremental solution yet (call update_incremental)")
        return _from_pose3(self._isam.calculateEstimatePose3(X(idx)))

    def marginal_covariance(self, idx: int) -> np.ndarray:
        """Marginal covariance of pose ``idx`` at the last optimum.

        Args:
            idx: Index of an existing pose.

        Returns:
            (6, 6) float64 covariance of the right perturbation ``delta`` in
            ``T_world_cam_true = T_world_cam_opt @ se3_exp(delta)``, ``delta = [v (m), omega (rad)]``.

        Raises:
            ValueError: On an unknown pose index.
            RuntimeError: If `optimize` has not been run since the graph last changed.
        """
        idx = self._check_known("idx", idx)
        if self._result is None:
            raise RuntimeError("call optimize() after the last change to the graph first")
        if idx not in self._kept:
            raise ValueError(f"pose {idx} was marginalised (backend.marginalize_frames): only keyframes have marginals")
        if self._marginals is None:  # one factorisation for all queries at this optimum
            self._marginals = gtsam.Marginals(self._graph, self._result)
        cov_gtsam = np.asarray(self._marginals.marginalCovariance(X(idx)), dtype=np.float64)
        # The [v, omega] <-> [omega, v] block swap is its own inverse, so the same function maps
        # GTSAM's order back to cemslam's.
        return cov_to_gtsam_order(cov_gtsam)

    # ------------------------------------------------------------------ marginalisation

    def _keep(self, idx: int, T_world: np.ndarray) -> None:
        """Make ``idx`` a graph variable with initial estimate ``T_world`` (4, 4)."""
        self._initial.insert(X(idx), _to_pose3(T_world))
        if not self._isam_released:
            self._new_values.insert(X(idx), _to_pose3(T_world))
        self._kept.add(idx)

    def _add_factor(self, factor: gtsam.NonlinearFactor, edge: tuple[int, int]) -> None:
        self._graph.add(factor)
        if not self._isam_released:
            self._new_graph.add(factor)
        self._edges.append(edge)

    def _promote(self, poses: list[int], factors: list[_Measurement]) -> None:
        """Make pending ``poses`` graph variables and add their ``factors`` as they are."""
        for p in poses:
            self._keep(p, self._pending.pop(p))
        for f in factors:
            noise = self._noise_from_floored(f.cov, f.robust)
            self._add_factor(gtsam.BetweenFactorPose3(X(f.i), X(f.j), _to_pose3(f.T), noise), (f.i, f.j))

    def _solve_segment(self, base: int, init: dict[int, np.ndarray], factors: list[_Measurement],
                       end: tuple[int, np.ndarray] | None, marginal_of: int | None = None
                       ) -> tuple[dict[int, np.ndarray], np.ndarray | None]:
        """Solve a segment in the frame of its base keyframe (fixed at the identity).

        Args:
            base: the keyframe the segment hangs from.
            init: initial ``T_base_p`` (4, 4) of every other pose ``p`` of the segment.
            factors: the segment's measurements.
            end: ``(index, T_base_end)``: also fix that pose (recovery between two optimised keyframes).
            marginal_of: also return the marginal covariance ([v, omega], right perturbation) of this pose.

        Returns:
            ``({p: T_base_p}, covariance or None)``.
        """
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        fixed = gtsam.noiseModel.Isotropic.Sigma(6, _FIXED_SIGMA)
        values.insert(X(base), gtsam.Pose3())
        graph.add(gtsam.PriorFactorPose3(X(base), gtsam.Pose3(), fixed))
        for p, T in init.items():
            values.insert(X(p), _to_pose3(T))
        if end is not None:
            if end[0] not in init:
                values.insert(X(end[0]), _to_pose3(end[1]))
            graph.add(gtsam.PriorFactorPose3(X(end[0]), _to_pose3(end[1]), fixed))
        for f in factors:
            graph.add(gtsam.BetweenFactorPose3(X(f.i), X(f.j), _to_pose3(f.T), self._noise_from_floored(f.cov, f.robust)))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(self.config.max_iterations))
        params.setRelativeErrorTol(float(self.config.relative_error_tol))
        params.setAbsoluteErrorTol(float(self.config.absolute_error_tol))
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        poses = {p: _from_pose3(result.atPose3(X(p))) for p in init}
        cov = None
        if marginal_of is not None:
            cov_g = np.asarray(gtsam.Marginals(graph, result).marginalCovariance(X(marginal_of)), dtype=np.float64)
            cov = cov_to_gtsam_order(cov_g)
            cov = self._floored(0.5 * (cov + cov.T), name="segment covariance")
        return poses, cov

    def _recover(self, kept: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Every pose's ``T_world_cam`` from the keyframes' ``kept``: closed segments are re-solved between
        their two keyframes, the open one (poses after the last keyframe) from its base."""
        out = dict(kept)
        for seg in self._segments:
            if seg.base not in kept or seg.end not in kept:
                continue
            T_w_base = kept[seg.base]
            T_base_end = se3_inv_np(T_w_base) @ kept[seg.end]
            init = {int(p): seg.pose(k) for k, p in enumerate(seg.poses)}
            local, _ = self._solve_segment(seg.base, init, seg.measurements(), (seg.end, T_base_end))
            out.update({p: T_w_base @ T for p, T in local.items()})
        return {idx: out[idx] for idx in sorted(out)}

    def _promote_pending(self) -> None:
        """Poses not marginalised by `add_keyframe` (e.g. the frames after the last keyframe) become variables."""
        if self._pending:
            self._promote(sorted(self._pending), self._pending_factors)
            self._pending_factors = []

    # ------------------------------------------------------------------ helpers

    def _check_known(self, name: str, idx: object) -> int:
        self._check_not_released()
        idx = _check_index(name, idx)
        if idx not in self._indices:
            raise ValueError(f"{name}={idx} is not a pose of the graph (add_pose it first)")
        return idx

    def _check_not_released(self) -> None:
        if self._released:
            raise RuntimeError("the pose graph was released (release): its factors and values are gone")

    def _noise_model(self, cov_v_omega: np.ndarray, robust: bool, name: str) -> gtsam.noiseModel.Base:
        """Floored GTSAM Gaussian (optionally robust) noise model from a [v, omega] covariance."""
        return self._noise_from_floored(self._floored(cov_v_omega, name), robust)

    def _floored(self, cov_v_omega: np.ndarray, name: str) -> np.ndarray:
        """The validated, symmetrised [v, omega] covariance with its eigenvalues floored at ``min_sigma**2``."""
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
        floor = self.config.min_sigma**2
        if eigval[0] < floor:
            logger.debug("%s: eigenvalues floored to %.3g (min was %.3g)", name, floor, eigval[0])
        eigval = np.maximum(eigval, floor)
        cov = (eigvec * eigval) @ eigvec.T
        return 0.5 * (cov + cov.T)

    def _noise_from_floored(self, cov: np.ndarray, robust: bool) -> gtsam.noiseModel.Base:
        """GTSAM noise model of a covariance already passed through `_floored`."""
        base = gtsam.noiseModel.Gaussian.Covariance(cov_to_gtsam_order(cov))
        if not robust or self.config.robust_kernel == "none":
            return base
        k = float(self.config.robust_k)
        if self.config.robust_kernel == "huber":
            estimator = gtsam.noiseModel.mEstimator.Huber.Create(k)
        else:
            estimator = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
        return gtsam.noiseModel.Robust.Create(estimator, base)

    def _check_gauge(self) -> None:
        """Raise ValueError unless every connected component of the graph holds a prior."""
        parent = {idx: idx for idx in self._kept}

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for i, j in self._edges:
            parent[find(i)] = find(j)
        anchored = {find(idx) for idx in self._priored}
        free = sorted(idx for idx in self._kept if find(idx) not in anchored)
        if free:
            shown = free[:10]
            raise ValueError(
                f"poses {shown}{'...' if len(free) > 10 else ''} are not connected to any prior "
                "(gauge freedom); add_prior at least one pose of each connected component"
            )


_FIXED_SIGMA = 1e-7
"""Standard deviation (m / rad) of the priors that hold a segment's keyframes fixed in its local solve."""


def se3_inv_np(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


@dataclass
class _Measurement:
    """A between-factor kept outside GTSAM: ``T_i_j`` (4, 4) and its [v, omega] covariance (6, 6)."""

    i: int
    j: int
    T: np.ndarray
    cov: np.ndarray
    robust: bool


class _IndexSet:
    """A set of non-negative pose indices kept as sorted runs of consecutive integers: a few bytes for a run's
    0, 1, ..., n - 1 (a Python set holds ~80 bytes per index). ``in``, `add`, ``len`` and truth value."""

    def __init__(self) -> None:
        self._starts: list[int] = []  # run k is range(_starts[k], _stops[k]); sorted, disjoint, not touching
        self._stops: list[int] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def __contains__(self, idx: object) -> bool:
        if not isinstance(idx, (int, np.integer)):
            return False
        k = bisect.bisect_right(self._starts, int(idx)) - 1
        return k >= 0 and idx < self._stops[k]

    def add(self, idx: int) -> None:
        """Add ``idx`` (no-op if present)."""
        if idx in self:
            return
        k = bisect.bisect_right(self._starts, idx)  # runs 0..k-1 start at or before idx
        joins_left = k > 0 and self._stops[k - 1] == idx
        joins_right = k < len(self._starts) and self._starts[k] == idx + 1
        if joins_left and joins_right:
            self._stops[k - 1] = self._stops[k]
            del self._starts[k], self._stops[k]
        elif joins_left:
            self._stops[k - 1] = idx + 1
        elif joins_right:
            self._starts[k] = idx
        else:
            self._starts.insert(k, idx)
            self._stops.insert(k, idx + 1)
        self._n += 1


class _Rows:
    """A growing (n, *row_shape) array kept in fixed-size chunks: appending never copies what is stored and
    adds no Python object per row (a doubling buffer would briefly hold the old and the new copy)."""

    def __init__(self, row_shape: tuple[int, ...], dtype: type | np.dtype, chunk_rows: int = 4096) -> None:
        self._row_shape = row_shape
        self._dtype = np.dtype(dtype)
        self._chunk = chunk_rows
        self._chunks: list[np.ndarray] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def extend(self, rows: np.ndarray) -> int:
        """Append ``rows`` (m, *row_shape) (cast to the store's dtype); returns the index of the first."""
        start = self._n
        done = 0
        while done < len(rows):
            k, off = divmod(self._n, self._chunk)
            if k == len(self._chunks):
                self._chunks.append(np.empty((self._chunk, *self._row_shape), dtype=self._dtype))
            m = min(self._chunk - off, len(rows) - done)
            self._chunks[k][off : off + m] = rows[done : done + m]
            done += m
            self._n += m
        return start

    def get(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` as one (stop - start, *row_shape) array (a view when they lie in one chunk)."""
        parts = []
        while start < stop:
            k, off = divmod(start, self._chunk)
            m = min(self._chunk - off, stop - start)
            parts.append(self._chunks[k][off : off + m])
            start += m
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts) if parts else np.empty((0, *self._row_shape), dtype=self._dtype)


_TRIU = np.triu_indices(6)
"""Indices of the 21 upper-triangle entries of a (6, 6) covariance (stored once: it is exactly symmetric)."""


@dataclass
class _Segment:
    """One closed segment as `_SegmentStore.get` returns it: the frames between keyframes ``base`` and ``end``."""

    base: int
    end: int
    poses: np.ndarray  # (m,) int64 frame indices of the inner poses
    T_base_p: np.ndarray = field(repr=False)  # (m, 3, 4) float32: their local solution, the recovery's start
    ij: np.ndarray = field(repr=False)  # (e, 2) int64
    T: np.ndarray = field(repr=False)  # (e, 3, 4) float64
    cov: np.ndarray = field(repr=False)  # (e, 6, 6) float64, floored (see PoseGraph._floored)
    robust: np.ndarray = field(repr=False)  # (e,) bool

    def pose(self, k: int) -> np.ndarray:
        T = np.eye(4)
        T[:3] = self.T_base_p[k]
        U, _, Vt = np.linalg.svd(T[:3, :3])  # float32 storage: re-orthonormalise
        T[:3, :3] = U @ Vt
        return T

    def measurements(self) -> list[_Measurement]:
        out = []
        for k in range(len(self.ij)):
            T = np.eye(4)
            T[:3] = self.T[k]
            out.append(_Measurement(int(self.ij[k, 0]), int(self.ij[k, 1]), T, self.cov[k], bool(self.robust[k])))
        return out


class _SegmentStore:
    """Every closed segment in shared chunked arrays (`_Rows`), ~600 bytes per frame and no Python objects.

    Per inner pose: its index (int64) and local pose (3, 4) float32; per measurement: ``(i, j)`` int64,
    ``T_i_j[:3]`` (3, 4) float64, the covariance's upper triangle (21,) float64 (exact: `PoseGraph._floored`
    returns an exactly symmetric matrix) and the robust flag; per segment: ``base, end`` and the row ranges.
    """

    def __init__(self) -> None:
        self._index = _Rows((6,), np.int64)  # base, end, first pose row, pose stop, first measurement row, stop
        self._poses = _Rows((), np.int64)
        self._T_base_p = _Rows((3, 4), np.float32)
        self._ij = _Rows((2,), np.int64)
        self._T = _Rows((3, 4), np.float64)
        self._cov = _Rows((21,), np.float64)
        self._robust = _Rows((), np.bool_)

    def __len__(self) -> int:
        return len(self._index)

    def add(self, base: int, end: int, poses: list[int], T_base_p: list[np.ndarray],
            factors: list[_Measurement]) -> None:
        """Store a segment: ``poses`` with their (4, 4) ``T_base_p`` and its ``factors``."""
        p0 = self._poses.extend(np.asarray(poses, dtype=np.int64))
        self._T_base_p.extend(np.stack([T[:3] for T in T_base_p]))
        m0 = self._ij.extend(np.array([(f.i, f.j) for f in factors], dtype=np.int64).reshape(-1, 2))
        self._T.extend(np.stack([f.T[:3] for f in factors]))
        self._cov.extend(np.stack([f.cov[_TRIU] for f in factors]))
        self._robust.extend(np.array([f.robust for f in factors], dtype=np.bool_))
        self._index.extend(np.array([[base, end, p0, p0 + len(poses), m0, m0 + len(factors)]], dtype=np.int64))

    def get(self, k: int) -> _Segment:
        """Segment ``k`` (in the order added) with its arrays rebuilt (covariances (e, 6, 6))."""
        base, end, p0, p1, m0, m1 = (int(v) for v in self._index.get(k, k + 1)[0])
        ut = self._cov.get(m0, m1)
        cov = np.empty((m1 - m0, 6, 6))
        cov[:, _TRIU[0], _TRIU[1]] = ut
        cov[:, _TRIU[1], _TRIU[0]] = ut
        return _Segment(base, end, self._poses.get(p0, p1), self._T_base_p.get(p0, p1), self._ij.get(m0, m1),
                        self._T.get(m0, m1), cov, self._robust.get(m0, m1))

    def __iter__(self) -> Iterator[_Segment]:
        return (self.get(k) for k in range(len(self)))
