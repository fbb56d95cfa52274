"""Segments of marginalised frames: the poses between two keyframes, stored compactly and solved locally.

With ``PoseGraphConfig.marginalize_frames`` only keyframes are variables of the pose graph. The poses added
between two keyframes and their between-factors form a *segment*: `solve_segment` solves it with the earlier
keyframe fixed (its relative pose and marginal covariance become one factor between the two keyframes), the
`SegmentStore` keeps its measurements in shared chunked arrays, and after the optimisation `recover_frames`
re-solves every segment with both keyframes fixed at their optimised poses, which gives every frame's pose.

Poses are (4, 4) float64 rigid transforms; covariances (6, 6) over a right perturbation, ``[v, omega]`` order.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cemslam.backend.compact import PoseMap
from cemslam.backend.graph_config import PoseGraphConfig
from cemslam.backend.gtsam_convert import floored_covariance, from_pose3, lm_params, noise_model, to_pose3
from cemslam.geometry.lie import cov_to_gtsam_order, se3_inv
from cemslam.rows import Rows

_FIXED_SIGMA = 1e-7
"""Standard deviation (m / rad) of the priors that hold a segment's keyframes fixed in its local solve."""


@dataclass
class Measurement:
    """A between-factor kept outside GTSAM: ``T_i_j`` (4, 4) and its [v, omega] covariance (6, 6)."""

    i: int
    j: int
    T: np.ndarray
    cov: np.ndarray
    robust: bool


_TRIU = np.triu_indices(6)
"""Indices of the 21 upper-triangle entries of a (6, 6) covariance (stored once: it is exactly symmetric)."""


@dataclass
class Segment:
    """One closed segment as `SegmentStore.get` returns it: the frames between keyframes ``base`` and ``end``."""

    base: int
    end: int
    poses: np.ndarray  # (m,) int64 frame indices of the inner poses
    T_base_p: np.ndarray = field(repr=False)  # (m, 3, 4) float32: their local solution, the recovery's start
    ij: np.ndarray = field(repr=False)  # (e, 2) int64
    T: np.ndarray = field(repr=False)  # (e, 3, 4) float64
    cov: np.ndarray = field(repr=False)  # (e, 6, 6) float64, floored (see `floored_covariance`)
    robust: np.ndarray = field(repr=False)  # (e,) bool

    def pose(self, k: int) -> np.ndarray:
        T = np.eye(4)
        T[:3] = self.T_base_p[k]
        U, _, Vt = np.linalg.svd(T[:3, :3])  # float32 storage: re-orthonormalise
        T[:3, :3] = U @ Vt
        return T

    def measurements(self) -> list[Measurement]:
        out = []
        for k in range(len(self.ij)):
            T = np.eye(4)
            T[:3] = self.T[k]
            out.append(Measurement(int(self.ij[k, 0]), int(self.ij[k, 1]), T, self.cov[k], bool(self.robust[k])))
        return out


class SegmentStore:
    """Every closed segment in shared chunked arrays (`Rows`), ~600 bytes per frame and no Python objects; the
    per-frame arrays keep their full chunks in a temporary file (memory stays at about two chunks of each).

    Per inner pose: its index (int64) and local pose (3, 4) float32; per measurement: ``(i, j)`` int64,
    ``T_i_j[:3]`` (3, 4) float64, the covariance's upper triangle (21,) float64 (exact: `floored_covariance`
    returns an exactly symmetric matrix) and the robust flag; per segment: ``base, end`` and the row ranges.
    """

    def __init__(self) -> None:
        self._index = Rows((6,), np.int64)  # base, end, first pose row, pose stop, first measurement row, stop
        # Per frame and per measurement: written once, read back at the end (`recover_frames`), so the full
        # chunks wait in a temporary file (`Rows` ``spill``) and memory does not grow with the run.
        self._poses = Rows((), np.int64, spill=True)
        self._T_base_p = Rows((3, 4), np.float32, spill=True)
        self._ij = Rows((2,), np.int64, spill=True)
        self._T = Rows((3, 4), np.float64, spill=True)
        self._cov = Rows((21,), np.float64, spill=True)
        self._robust = Rows((), np.bool_, spill=True)

    def __len__(self) -> int:
        return len(self._index)

    def add(self, base: int, end: int, poses: list[int], T_base_p: list[np.ndarray],
            factors: list[Measurement]) -> None:
        """Store a segment: ``poses`` with their (4, 4) ``T_base_p`` and its ``factors``."""
        p0 = self._poses.extend(np.asarray(poses, dtype=np.int64))
        self._T_base_p.extend(np.stack([T[:3] for T in T_base_p]))
        m0 = self._ij.extend(np.array([(f.i, f.j) for f in factors], dtype=np.int64).reshape(-1, 2))
        self._T.extend(np.stack([f.T[:3] for f in factors]))
        self._cov.extend(np.stack([f.cov[_TRIU] for f in factors]))
        self._robust.extend(np.array([f.robust for f in factors], dtype=np.bool_))
        self._index.extend(np.array([[base, end, p0, p0 + len(poses), m0, m0 + len(factors)]], dtype=np.int64))

    def get(self, k: int) -> Segment:
        """Segment ``k`` (in the order added) with its arrays rebuilt (covariances (e, 6, 6))."""
        base, end, p0, p1, m0, m1 = (int(v) for v in self._index.get(k, k + 1)[0])
        ut = self._cov.get(m0, m1)
        cov = np.empty((m1 - m0, 6, 6))
        cov[:, _TRIU[0], _TRIU[1]] = ut
        cov[:, _TRIU[1], _TRIU[0]] = ut
        return Segment(base, end, self._poses.get(p0, p1), self._T_base_p.get(p0, p1), self._ij.get(m0, m1),
                        self._T.get(m0, m1), cov, self._robust.get(m0, m1))

    def keyframes(self, k: int) -> tuple[int, int]:
        """``(base, end)`` of segment ``k``."""
        base, end = (int(v) for v in self._index.get(k, k + 1)[0, :2])
        return base, end

    def inner_poses(self, k: int) -> np.ndarray:
        """(m,) int64 frame indices of segment ``k``'s inner poses."""
        p0, p1 = (int(v) for v in self._index.get(k, k + 1)[0, 2:4])
        return self._poses.get(p0, p1)

    def __iter__(self) -> Iterator[Segment]:
        return (self.get(k) for k in range(len(self)))


def solve_segment(config: PoseGraphConfig, base: int, init: dict[int, np.ndarray], factors: list[Measurement],
                  end: tuple[int, np.ndarray] | None, marginal_of: int | None = None
                  ) -> tuple[dict[int, np.ndarray], np.ndarray | None]:
    """Solve a segment in the frame of its base keyframe (fixed at the identity) with Levenberg-Marquardt.

    Args:
        config: The pose graph's settings (LM stops, robust kernel, covariance floor).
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
        values.insert(X(p), to_pose3(T))
    if end is not None:
        if end[0] not in init:
            values.insert(X(end[0]), to_pose3(end[1]))
        graph.add(gtsam.PriorFactorPose3(X(end[0]), to_pose3(end[1]), fixed))
    for f in factors:
        noise = noise_model(f.cov, f.robust, config.robust_kernel, config.robust_k)
        graph.add(gtsam.BetweenFactorPose3(X(f.i), X(f.j), to_pose3(f.T), noise))
    params = lm_params(config.max_iterations, config.relative_error_tol, config.absolute_error_tol)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    poses = {p: from_pose3(result.atPose3(X(p))) for p in init}
    cov = None
    if marginal_of is not None:
        cov_g = np.asarray(gtsam.Marginals(graph, result).marginalCovariance(X(marginal_of)), dtype=np.float64)
        cov = cov_to_gtsam_order(cov_g)
        cov = floored_covariance(0.5 * (cov + cov.T), config.min_sigma, name="segment covariance")
    return poses, cov


def recover_frames(config: PoseGraphConfig, segments: SegmentStore, kept: dict[int, np.ndarray]) -> PoseMap:
    """Every pose's ``T_world_cam`` (4, 4) from the keyframes' ``kept`` poses, by index (one array filled in place,
    not an object per frame: at the end of a long run this is the largest thing built).

    Closed segments are re-solved with both keyframes fixed at their ``kept`` poses; a segment whose keyframes
    are not both in ``kept`` is left out.
    """
    recovered = [k for k in range(len(segments)) if all(i in kept for i in segments.keyframes(k))]
    kept_idx = np.fromiter(kept, dtype=np.int64, count=len(kept))
    indices = np.unique(np.concatenate([kept_idx, *(segments.inner_poses(k) for k in recovered)]))
    T_world_cam = np.empty((len(indices), 4, 4))
    for i, T in zip(np.searchsorted(indices, kept_idx).tolist(), kept.values(), strict=True):
        T_world_cam[i] = T
    for k in recovered:  # (after the keyframes, in order: where poses repeat, the last one wins)
        seg = segments.get(k)
        T_w_base = kept[seg.base]
        T_base_end = se3_inv(T_w_base) @ kept[seg.end]
        init = {int(p): seg.pose(m) for m, p in enumerate(seg.poses)}
        local, _ = solve_segment(config, seg.base, init, seg.measurements(), (seg.end, T_base_end))
        for i, T in zip(np.searchsorted(indices, list(local)).tolist(), local.values(), strict=True):
            T_world_cam[i] = T_w_base @ T
    return PoseMap(indices, T_world_cam)
