"""Incremental smoothing (GTSAM's ISAM2) beside the pose graph's batch solver, over a bounded window.

ISAM2 sees only the factors and values added since its last update (GTSAM's incremental API): the pose graph
queues each new factor and value here as well as in its full graph, and `IncrementalSolver.update` passes the
queue on. Poses come back as (4, 4) float64 ``T_world_cam`` (camera -> world, metres), keyed by pose index.

Bounded memory (``window`` > 0). ISAM2's Bayes tree holds ~10 KB per variable on a loopy pose graph, so on a long
run it would outgrow everything else the run keeps. With a window, ISAM2 holds the newest variables only:

* When it would hold more than ``window`` free variables, it is rebuilt over the newest ``window // 2`` (the
  *anchor* is the oldest of them). The variables before the anchor keep their current estimates (*frozen*);
  those that share a factor with the window enter the new ISAM2 held by a tight prior at that estimate.
* A new factor that reaches a variable before the anchor (a loop closure to an old place) cannot be absorbed by
  the window alone: the full graph is solved once (Gauss-Newton from the current estimates, at most
  `SOLVE_ITERATIONS`), every estimate becomes that solution, and ISAM2 is rebuilt over the newest ``window // 2``
  variables.

Until a run has more than ``window`` variables this is exactly one ISAM2 over all of them. Memory is then
bounded by ``window`` (plus the batch's working memory at old loop closures, which the final batch needs
anyway) instead of growing with the run.
"""

from __future__ import annotations

import logging
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cemslam.backend.gtsam_convert import from_pose3

log = logging.getLogger(__name__)

SOLVE_ITERATIONS = 5
"""Gauss-Newton iterations of the full-graph solve at a loop behind the window, from the current estimates. Like
ISAM2's one step per update, the online estimate needs no exact convergence (the final batch has it); measured
against Levenberg-Marquardt: docs/tuning/speed.md."""

_FROZEN_SIGMA = 1e-7
"""Standard deviation (m / rad) of the priors that hold frozen variables at their estimates in a rebuilt ISAM2."""


def _index(key: int) -> int:
    return int(gtsam.symbolIndex(key))


class IncrementalSolver:
    """ISAM2 over pose variables ``X(idx)``, fed in batches of new factors and values.

    Args:
        window: the most variables ISAM2 holds free (0: no bound, one ISAM2 over every variable). Variables
            must be added in increasing index order once a window is in use (keyframes are).
        relative_error_tol, absolute_error_tol: stops of the full-graph solve at a factor that reaches behind the
            window (Gauss-Newton, at most `SOLVE_ITERATIONS` iterations).

    Attributes:
        released: `release` was called: nothing is queued any more and `update` raises RuntimeError.
        restarts: how often ISAM2 was rebuilt over the window (``window`` > 0).
        batches: how many of those rebuilds followed a full-graph solve (a factor reaching behind the window).
        batch_s, batch_max_s: time in those solves, seconds: in all of them and in the longest.
    """

    def __init__(self, window: int = 0, relative_error_tol: float = 1e-6, absolute_error_tol: float = 1e-9) -> None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 0:
            raise ValueError(f"window must be an integer >= 0, got {window!r}")
        self.window = int(window)
        # The full solve's attempts, in order (`_full_solve`): Gauss-Newton with Cholesky, with QR, then LM with QR.
        self._solvers: list[tuple[str, type, object]] = []
        for label, linear in (("Cholesky", "MULTIFRONTAL_CHOLESKY"), ("QR", "MULTIFRONTAL_QR")):
            gn = gtsam.GaussNewtonParams()
            gn.setMaxIterations(SOLVE_ITERATIONS)
            gn.setRelativeErrorTol(float(relative_error_tol))
            gn.setAbsoluteErrorTol(float(absolute_error_tol))
            gn.setLinearSolverType(linear)
            self._solvers.append((f"Gauss-Newton ({label})", gtsam.GaussNewtonOptimizer, gn))
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(SOLVE_ITERATIONS)
        lm.setLinearSolverType("MULTIFRONTAL_QR")
        self._solvers.append(("Levenberg-Marquardt (QR)", gtsam.LevenbergMarquardtOptimizer, lm))
        self._isam: gtsam.ISAM2 | None = None  # created at the first `update`
        self.released = False
        self.restarts = 0
        self.batches = 0
        self.batch_s = 0.0
        self.batch_max_s = 0.0
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._anchor = 0  # variables with index >= anchor are free in ISAM2, the others frozen
        self._n_free = 0  # free variables in ISAM2
        self._frozen = gtsam.Values()  # estimates of the variables before the anchor

    def add_factor(self, factor: gtsam.NonlinearFactor) -> None:
        """Queue a factor for the next `update` (ignored once released)."""
        if not self.released:
            self._new_graph.add(factor)

    def add_value(self, idx: int, pose: gtsam.Pose3) -> None:
        """Queue the initial estimate of pose variable ``X(idx)`` for the next `update` (ignored once released)."""
        if not self.released:
            self._new_values.insert(X(idx), pose)

    def update(self, graph: gtsam.NonlinearFactorGraph | None = None) -> int:
        """Pass the queued factors and values to ISAM2.

        The first update must include a prior (or GTSAM reports an indeterminant system).

        Args:
            graph: the full factor graph, the queued factors included (needed with a ``window``: the rebuilds
                take the window's factors from it, and a factor reaching behind the window solves all of it).

        Returns:
            The number of new factors passed.

        Raises:
            RuntimeError: after `release`.
            ValueError: a window without ``graph``, or a new variable before the anchor.
        """
        if self.released:
            raise RuntimeError("the incremental solver was released (release_incremental)")
        n_new = int(self._new_graph.size())
        n_values = int(self._new_values.size())
        if n_new == 0 and n_values == 0:
            return 0
        if self._isam is None:
            self._isam = self._make_isam()
            self._isam.update(self._new_graph, self._new_values)
            self._n_free = n_values
        elif not self.window:
            self._isam.update(self._new_graph, self._new_values)
        else:
            if graph is None:
                raise ValueError("a windowed incremental solver needs the full graph at each update")
            new_idx = [_index(k) for k in self._new_values.keys()]
            if new_idx and min(new_idx) < self._anchor:
                raise ValueError(f"variable {min(new_idx)} is before the window's anchor {self._anchor}")
            behind = self._reaches_behind()
            if behind is None and self._n_free + n_values <= self.window:
                self._isam.update(self._new_graph, self._new_values)
                self._n_free += n_values
            else:  # ISAM2 rebuilt over the newest variables, after a full solve when a factor reaches behind
                values = self._current_values()
                values.insert(self._new_values)
                if behind is not None:
                    log.info("incremental: factor %s reaches behind the window (anchor %d): full solve of %d "
                             "variables", behind, self._anchor, values.size())
                    t0 = time.perf_counter()
                    values = self._full_solve(graph, values)
                    dt = time.perf_counter() - t0
                    self.batches += 1
                    self.batch_s += dt
                    self.batch_max_s = max(self.batch_max_s, dt)
                self._restart(graph, values)
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        return n_new

    def release(self) -> None:
        """Free ISAM2 and the queue; later updates raise RuntimeError and the queries find nothing."""
        self._isam = None
        self.released = True
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._frozen = gtsam.Values()

    def estimate(self) -> gtsam.Values | None:
        """The current estimate of every variable passed so far; None before the first update or once released."""
        return None if self._isam is None else self._current_values()

    def poses(self, indices: list[int] | set[int] | dict[int, object]) -> dict[int, np.ndarray]:
        """Estimates of several poses from one ``calculateEstimate`` (index -> (4, 4) ``T_world_cam``).

        Poses not (yet) in the incremental solution are left out.
        """
        if self._isam is None:
            return {}
        rows = {**_pose_rows(self._frozen), **_pose_rows(self._isam.calculateEstimate(), self._anchor)}
        out = {}
        for k in indices:
            r = rows.get(int(k))
            if r is not None:
                T = np.eye(4)
                T[:3, :3] = r[:9].reshape(3, 3)
                T[:3, 3] = r[9:]
                out[int(k)] = T
        return out

    def pose(self, idx: int) -> np.ndarray | None:
        """Estimate of one pose (cheaper than `estimate`), (4, 4) ``T_world_cam``; None if not passed yet."""
        if self._isam is None:
            return None
        if idx < self._anchor:
            return from_pose3(self._frozen.atPose3(X(idx))) if self._frozen.exists(X(idx)) else None
        if not self._isam.valueExists(X(idx)):
            return None
        return from_pose3(self._isam.calculateEstimatePose3(X(idx)))

    # -- the window ----------------------------------------------------------------------------------------------

    @staticmethod
    def _make_isam() -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        # QR, not the default Cholesky: with a weak factor next to stiff ones (a tracking-loss bridge,
        # sigma ~0.5 m, beside front-end edges floored at min_sigma) Cholesky's Schur complements cancel
        # catastrophically and ISAM2 reports an indeterminate system; QR works on the square root.
        params.setFactorization("QR")
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1
        return gtsam.ISAM2(params)

    def _full_solve(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Values:
        """The full graph solved from ``values`` by Gauss-Newton (`SOLVE_ITERATIONS`): with Cholesky, else QR (2.5x
        slower; for the reason ISAM2 uses it, `_make_isam`: beside a tracking-loss bridge Cholesky can report an
        indeterminate system), else Levenberg-Marquardt with QR, whose damping keeps the system solvable."""
        for k, (name, make, params) in enumerate(self._solvers):
            try:
                optimizer = make(graph, values, params)
                result = optimizer.optimize()
            except RuntimeError as e:  # GTSAM's IndeterminantLinearSystemException
                if k == len(self._solvers) - 1:
                    raise
                log.info("incremental: %s failed (%s); trying %s", name,
                         (str(e).strip().splitlines() or [type(e).__name__])[0], self._solvers[k + 1][0])
                continue
            log.debug("incremental: full solve by %s, %d iterations", name, optimizer.iterations())
            return result
        raise AssertionError("unreachable")

    def _reaches_behind(self) -> tuple[int, ...] | None:
        """The variables of the first queued factor that touches a variable before the anchor, or None."""
        for k in range(int(self._new_graph.size())):
            idx = tuple(_index(key) for key in self._new_graph.at(k).keys())
            if min(idx) < self._anchor:
                return idx
        return None

    def _current_values(self) -> gtsam.Values:
        """Frozen estimates and ISAM2's estimates of the free variables, in one `gtsam.Values`."""
        assert self._isam is not None
        values = gtsam.Values(self._frozen)
        est = self._isam.calculateEstimate()
        if self._anchor == 0:
            values.insert(est)
            return values
        for key in est.keys():
            if _index(key) >= self._anchor:
                values.insert(key, est.atPose3(key))
        return values

    def _restart(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Rebuild ISAM2 over the newest ``window // 2`` variables of ``values`` (every variable's estimate)."""
        order = sorted(_index(k) for k in values.keys())
        keep = max(1, self.window // 2)
        self._anchor = order[max(0, len(order) - keep)]
        self._frozen = gtsam.Values()
        for idx in order:
            if idx >= self._anchor:
                break
            self._frozen.insert(X(idx), values.atPose3(X(idx)))
        sub = gtsam.NonlinearFactorGraph()
        held: set[int] = set()
        for k in range(int(graph.size())):
            factor = graph.at(k)
            idx = [_index(key) for key in factor.keys()]
            if max(idx) >= self._anchor:
                sub.add(factor)
                held.update(i for i in idx if i < self._anchor)
        sub_values = gtsam.Values()
        for idx in order:
            if idx >= self._anchor or idx in held:
                sub_values.insert(X(idx), values.atPose3(X(idx)))
        tight = gtsam.noiseModel.Isotropic.Sigma(6, _FROZEN_SIGMA)
        for idx in sorted(held):
            sub.add(gtsam.PriorFactorPose3(X(idx), values.atPose3(X(idx)), tight))
        self._isam = self._make_isam()
        self._isam.update(sub, sub_values)
        self._n_free = sum(1 for idx in order if idx >= self._anchor)
        self.restarts += 1
        log.debug("incremental: ISAM2 rebuilt over variables %d.. (%d free, %d held)", self._anchor, self._n_free,
                  len(held))


def _pose_rows(values: gtsam.Values, start: int = 0) -> dict[int, np.ndarray]:
    """Pose index -> (12,) row-major rotation then translation, for the variables of ``values`` from ``start``."""
    keys = np.asarray(values.keys(), dtype=np.uint64)
    if keys.size == 0:
        return {}
    M = np.asarray(gtsam.utilities.extractPose3(values))  # (n, 12) rows in key order
    return {int(k): M[r] for r, k in enumerate(keys - np.uint64(X(0))) if int(k) >= start}
