"""GTSAM pose graph over camera poses: priors, relative-motion factors, LM optimisation, marginals.

Conventions (see `cemslam.geometry.lie`):
  * Every pose in and out is a numpy float64 (4, 4) rigid transform. ``T_world_cam`` maps camera
    points to world points; ``T_i_j`` maps frame-j points into frame i, so ``T_world_j =
    T_world_i @ T_i_j``. Translations are in metres, rotations in radians.
  * Covariances passed in and returned are (6, 6) over a *right* perturbation with the twist ordered
    ``[v, omega]`` (cemslam order): ``T_true = T_est @ se3_exp(delta)``, ``delta ~ N(0, cov_v_omega)``.
    This is GTSAM's own convention for Pose3 (``retract`` is ``T @ Expmap(xi)``), except that GTSAM
    orders the tangent ``[omega, v]``; the reordering is done only with `cov_to_gtsam_order`.
  * `gtsam.Pose3` objects never leave the graph's modules: this facade, `cemslam.backend.gtsam_convert`
    (poses, covariance floors, noise models), `cemslam.backend.incremental` (ISAM2) and
    `cemslam.backend.segments` (marginalised frames). The settings are `PoseGraphConfig`
    (`cemslam.backend.graph_config`, importable from here too).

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

import array
import logging
from collections import Counter

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cemslam.backend.compact import IndexSet, PoseMap
from cemslam.backend.graph_config import PoseGraphConfig
from cemslam.backend.gtsam_convert import floored_covariance, from_pose3, lm_params, noise_model, rigid_transform, to_pose3
from cemslam.backend.incremental import IncrementalSolver
from cemslam.backend.segments import Measurement, SegmentStore, recover_frames, solve_segment
from cemslam.geometry.lie import cov_to_gtsam_order, se3_inv

__all__ = ["PoseGraph", "PoseGraphConfig"]

logger = logging.getLogger(__name__)

_PRIOR_KIND = "prior"


def _check_index(name: str, idx: object) -> int:
    if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {idx!r}")
    if idx < 0:
        raise ValueError(f"{name} must be >= 0, got {idx}")
    return int(idx)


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
        self._indices = IndexSet()
        self._kind_counts: Counter[str] = Counter()
        self._edges = array.array("q")  # i0, j0, i1, j1, ...: the graph's factor edges (8 bytes per index)
        self._priored: set[int] = set()
        self._result: gtsam.Values | None = None  # last optimised values; None once the graph changes
        # ISAM2 gets every factor and value too; the full graph above is kept for batch LM and marginals.
        self._incremental = IncrementalSolver(config.incremental_window, config.relative_error_tol,
                                              config.absolute_error_tol)
        self._released = False  # `release` was called: the graph is gone
        self._default_prior_cov = np.diag([config.prior_sigma_trans_m**2] * 3 + [config.prior_sigma_rot_rad**2] * 3)
        # Frame marginalisation (``marginalize_frames``): graph variables, poses and factors of the open
        # segment, and the closed segments kept for recovering their frames' poses.
        self._kept: set[int] = set()
        self._pending: dict[int, np.ndarray] = {}
        self._pending_factors: list[Measurement] = []
        self._segments = SegmentStore()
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
        T = rigid_transform("T_world_cam_init", T_world_cam_init)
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
        T = rigid_transform("T_world_cam", T_world_cam)
        if idx in self._pending:
            self.add_keyframe(idx)  # a pose with a prior is always a graph variable
        cov = self._default_prior_cov if cov_v_omega is None else cov_v_omega
        noise = self._noise(self._floored(cov, name="cov_v_omega"), robust=False)
        factor = gtsam.PriorFactorPose3(X(idx), to_pose3(T), noise)
        self._graph.add(factor)
        self._incremental.add_factor(factor)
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
        T = rigid_transform("T_i_j", T_i_j)
        cov = self._floored(cov_v_omega, name="cov_v_omega")
        self._kind_counts[kind] += 1
        self._result = None
        if i in self._pending or j in self._pending:
            self._pending_factors.append(Measurement(i, j, T, cov, bool(robust)))
            return
        noise = self._noise(cov, bool(robust))
        self._add_factor(gtsam.BetweenFactorPose3(X(i), X(j), to_pose3(T), noise), (i, j))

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
        T_world_base = from_pose3(self._initial.atPose3(X(base)))
        T_base_world = se3_inv(T_world_base)
        init = {p: T_base_world @ self._pending[p] for p in seg_poses}
        if len(seg_poses) == 1 and len(factors) == 1 and factors[0].i == base:
            f = factors[0]  # one factor from the keyframe: nothing to marginalise
            T_rel, cov, local, robust = f.T, f.cov, {idx: f.T}, f.robust
        else:
            local, cov = solve_segment(self.config, base, init, factors, None, marginal_of=idx)
            T_rel, robust = local[idx], any(f.robust for f in factors)
        inner = [p for p in seg_poses if p != idx]
        if inner:
            self._segments.add(base, idx, inner, [local[p] for p in inner], factors)
        T_world_idx = self._pending[idx]  # the caller's initial estimate, as without marginalisation
        for p in seg_poses:
            del self._pending[p]
        self._pending_factors = rest
        self._keep(idx, T_world_idx)
        noise = self._noise(self._floored(cov, name="segment covariance"), robust)
        self._add_factor(gtsam.BetweenFactorPose3(X(base), X(idx), to_pose3(rigid_transform("T", T_rel)), noise),
                         (base, idx))

    # ------------------------------------------------------------------ solving

    def optimize(self) -> PoseMap:
        """Optimise all poses with Levenberg-Marquardt, starting from the initial estimates.

        Always starts from the values given to `add_pose` (not from a previous optimum). Fills
        `last_stats` and logs the errors and iteration count.

        Returns:
            Pose index -> optimised (4, 4) float64 ``T_world_cam`` (a `PoseMap`: one array, read-only).

        Raises:
            ValueError: If the graph has no poses, or a connected component has no prior (gauge
                freedom).
        """
        self._check_not_released()
        if not self._indices:
            raise ValueError("the pose graph has no poses")
        self._promote_pending()
        self._check_gauge()
        params = lm_params(self.config.max_iterations, self.config.relative_error_tol, self.config.absolute_error_tol)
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
        kept = {idx: from_pose3(result.atPose3(X(idx))) for idx in self._kept}
        return recover_frames(self.config, self._segments, kept)

    def update_incremental(self) -> int:
        """Feed the factors and poses added since the last call to ISAM2 (incremental smoothing).

        Each call passes only the new factors and values, as GTSAM's ISAM2 expects. The first call must
        include a prior (or GTSAM reports an indeterminant system).

        Returns:
            The number of new factors passed.

        Raises:
            RuntimeError: after `release_incremental`.
        """
        if self._incremental.released:
            raise RuntimeError("the incremental solver was released (release_incremental)")
        self._promote_pending()
        return self._incremental.update(self._graph)

    def release(self) -> None:
        """Free everything but `last_stats` (factors, values, segments, solvers) once the results are read.

        Any later call that needs the graph (adding, optimising, marginals, estimates) raises RuntimeError.
        """
        self.release_incremental()
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()
        self._result = None
        self._marginals = None
        self._segments = SegmentStore()
        self._pending = {}
        self._pending_factors = []
        self._edges = array.array("q")
        self._kept = set()
        self._priored = set()
        self._indices = IndexSet()
        self._released = True

    def release_incremental(self) -> None:
        """Free the incremental solver (ISAM2, ~6 KB per keyframe) once it is no longer needed.

        The batch `optimize` and `marginal_covariance` do not use it, so calling this before them lets their
        working memory reuse ISAM2's (measured: docs/tuning/backend.md). Afterwards
        `update_incremental` raises RuntimeError and the ``incremental_*`` queries find nothing.
        """
        self._incremental.release()

    def incremental_estimate(self) -> PoseMap:
        """Current ISAM2 estimate of every pose passed to it so far (index -> (4, 4) ``T_world_cam``, a `PoseMap`).

        Also fills `last_stats` (errors of the full graph at that estimate; ``iterations`` 0).
        """
        est = self._incremental.estimate()
        if est is None:
            return PoseMap.from_dict({})
        kept = {idx: from_pose3(est.atPose3(X(idx))) for idx in self._kept if est.exists(X(idx))}
        complete = len(kept) == len(self._kept)
        self.last_stats = {
            "initial_error": float(self._graph.error(self._initial)),
            "final_error": float(self._graph.error(est)) if complete else float("nan"),
            "iterations": 0,
            "n_factors": dict(self._kind_counts),
            "n_poses": len(self._indices),
            "n_graph_poses": len(self._kept),
        }
        return recover_frames(self.config, self._segments, kept) if complete else PoseMap.from_dict(kept)

    def incremental_report(self) -> dict[str, int]:
        """What the incremental solver did (for the run's report; still there after `release`): ``window``
        (``incremental_window``), ``restarts`` (ISAM2 rebuilt over the window), ``full_solves`` (of those, after a
        factor reaching behind the window solved the full graph) and their time in seconds, ``full_solve_s`` in all
        and ``full_solve_max_s`` the longest."""
        inc = self._incremental
        return {"window": inc.window, "restarts": inc.restarts, "full_solves": inc.batches,
                "full_solve_s": round(inc.batch_s, 4), "full_solve_max_s": round(inc.batch_max_s, 4)}

    def incremental_poses(self, indices: list[int] | set[int] | dict[int, object]) -> dict[int, np.ndarray]:
        """ISAM2 estimates of several poses from one ``calculateEstimate`` (index -> (4, 4) ``T_world_cam``).

        Poses not (yet) in the incremental solution are left out.
        """
        return self._incremental.poses(indices)

    def incremental_pose(self, idx: int) -> np.ndarray:
        """ISAM2 estimate of one pose (cheaper than `incremental_estimate`).

        Raises:
            ValueError: ``idx`` has not been passed to ISAM2 yet.
        """
        idx = self._check_known("idx", idx)
        T = self._incremental.pose(idx)
        if T is None:
            raise ValueError(f"pose {idx} is not in the incremental solution yet (call update_incremental)")
        return T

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
        self._initial.insert(X(idx), to_pose3(T_world))
        self._incremental.add_value(idx, to_pose3(T_world))
        self._kept.add(idx)

    def _add_factor(self, factor: gtsam.NonlinearFactor, edge: tuple[int, int]) -> None:
        self._graph.add(factor)
        self._incremental.add_factor(factor)
        self._edges.extend(edge)

    def _promote(self, poses: list[int], factors: list[Measurement]) -> None:
        """Make pending ``poses`` graph variables and add their ``factors`` as they are."""
        for p in poses:
            self._keep(p, self._pending.pop(p))
        for f in factors:
            noise = self._noise(f.cov, f.robust)
            self._add_factor(gtsam.BetweenFactorPose3(X(f.i), X(f.j), to_pose3(f.T), noise), (f.i, f.j))

    def _promote_pending(self) -> None:
        """Poses not marginalised by `add_keyframe` (e.g. the frames after the last keyframe) become variables."""
        if self._pending:
            self._promote(sorted(self._pending), self._pending_factors)
            self._pending_factors = []

    # ------------------------------------------------------------------ checks and noise

    def _check_known(self, name: str, idx: object) -> int:
        self._check_not_released()
        idx = _check_index(name, idx)
        if idx not in self._indices:
            raise ValueError(f"{name}={idx} is not a pose of the graph (add_pose it first)")
        return idx

    def _check_not_released(self) -> None:
        if self._released:
            raise RuntimeError("the pose graph was released (release): its factors and values are gone")

    def _floored(self, cov_v_omega: np.ndarray, name: str) -> np.ndarray:
        """`floored_covariance` at the config's ``min_sigma``."""
        return floored_covariance(cov_v_omega, self.config.min_sigma, name)

    def _noise(self, cov: np.ndarray, robust: bool) -> gtsam.noiseModel.Base:
        """`noise_model` of a covariance already passed through `_floored`, with the config's robust kernel."""
        return noise_model(cov, robust, self.config.robust_kernel, self.config.robust_k)

    def _check_gauge(self) -> None:
        """Raise ValueError unless every connected component of the graph holds a prior."""
        parent = {idx: idx for idx in self._kept}

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for i, j in zip(self._edges[::2], self._edges[1::2], strict=True):
            parent[find(i)] = find(j)
        anchored = {find(idx) for idx in self._priored}
        free = sorted(idx for idx in self._kept if find(idx) not in anchored)
        if free:
            shown = free[:10]
            raise ValueError(
                f"poses {shown}{'...' if len(free) > 10 else ''} are not connected to any prior "
                "(gauge freedom); add_prior at least one pose of each connected component"
            )
