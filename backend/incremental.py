"""Incremental smoothing (GTSAM's ISAM2) beside the pose graph's batch solver.

ISAM2 sees only the factors and values added since its last update (GTSAM's incremental API): the pose graph
queues each new factor and value here as well as in its full graph, and `IncrementalSolver.update` passes the
queue on. Poses come back as (4, 4) float64 ``T_world_cam`` (camera -> world, metres), keyed by pose index.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cemslam.backend.gtsam_convert import from_pose3


class IncrementalSolver:
    """ISAM2 over pose variables ``X(idx)``, fed in batches of new factors and values.

    Attributes:
        released: `release` was called: nothing is queued any more and `update` raises RuntimeError.
    """

    def __init__(self) -> None:
        self._isam: gtsam.ISAM2 | None = None  # created at the first `update`
        self.released = False
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()

    def add_factor(self, factor: gtsam.NonlinearFactor) -> None:
        """Queue a factor for the next `update` (ignored once released)."""
        if not self.released:
            self._new_graph.add(factor)

    def add_value(self, idx: int, pose: gtsam.Pose3) -> None:
        """Queue the initial estimate of pose variable ``X(idx)`` for the next `update` (ignored once released)."""
        if not self.released:
            self._new_values.insert(X(idx), pose)

    def update(self) -> int:
        """Pass the queued factors and values to ISAM2.

        The first update must include a prior (or GTSAM reports an indeterminant system).

        Returns:
            The number of new factors passed.

        Raises:
            RuntimeError: after `release`.
        """
        if self.released:
            raise RuntimeError("the incremental solver was released (release_incremental)")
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
        """Free ISAM2 and the queue; later updates raise RuntimeError and the queries find nothing."""
        self._isam = None
        self.released = True
        self._new_graph = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()

    def estimate(self) -> gtsam.Values | None:
        """ISAM2's current estimate of every variable passed so far; None before the first update or once released."""
        return None if self._isam is None else self._isam.calculateEstimate()

    def poses(self, indices: list[int] | set[int] | dict[int, object]) -> dict[int, np.ndarray]:
        """Estimates of several poses from one ``calculateEstimate`` (index -> (4, 4) ``T_world_cam``).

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

    def pose(self, idx: int) -> np.ndarray | None:
        """Estimate of one pose (cheaper than `estimate`), (4, 4) ``T_world_cam``; None if not passed yet."""
        if self._isam is None or not self._isam.valueExists(X(idx)):
            return None
        return from_pose3(self._isam.calculateEstimatePose3(X(idx)))
