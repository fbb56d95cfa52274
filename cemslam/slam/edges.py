"""Front-end edges: relative-motion measurements between two frames, and the log the tracker keeps of them."""

from __future__ import annotations

import collections
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from cemslam.frontend.odometry import Odometry
from cemslam.geometry.lie import rotation_angle_deg


@dataclass
class Edge:
    """A relative-motion measurement between two frames.

    ``kind``: ``"odometry"`` (frame ``i = j - 1`` to ``j``), ``"keyframe"`` (keyframe ``i`` to frame ``j``) or
    ``"bridge"`` (a weak factor over a lost pair, see `cemslam.slam.tracking_loss`).
    """

    i: int
    j: int
    odometry: Odometry
    kind: str
    cov_v_omega: np.ndarray | None = None
    """(6, 6) ``[v, omega]`` covariance the graph gets, if not the front end's (a keyframe edge's, calibrated)."""

    def graph_covariance(self) -> np.ndarray:
        """(6, 6) ``[v, omega]``: the covariance this edge enters the pose graph with."""
        return self.odometry.cov_v_omega if self.cov_v_omega is None else self.cov_v_omega


class EdgeLog:
    """The tracker's front-end edges: the most recent ``window`` in full, running statistics of all.

    Iterating, ``len`` and indexing (``log[-2:]``) see the recent edges only, so memory does not grow with
    the run; `count` and `summary` cover every edge ever added.
    """

    def __init__(self, window: int = 1000) -> None:
        self._recent: collections.deque[Edge] = collections.deque(maxlen=max(2, window))
        self._counts: collections.Counter[str] = collections.Counter()
        self._sums: dict[str, np.ndarray] = {}  # kind -> [n, inlier sum, iteration sum, rms sum, rms n, refits,
        #   masks that stood, masks dropped, refined from the prediction]

    def append(self, edge: Edge) -> None:
        self._recent.append(edge)
        self._counts[edge.kind] += 1
        q = edge.odometry.quality
        acc = self._sums.setdefault(edge.kind, np.zeros(9))
        rms_ok = bool(np.isfinite(q.rms_residual_px))
        acc += (1.0, q.inlier_ratio if np.isfinite(q.inlier_ratio) else 0.0, q.iterations,
                q.rms_residual_px if rms_ok else 0.0, float(rms_ok), float(q.background_fit), float(q.dynamic_kept > 0),
                float(q.mover_mask_dropped), float(q.from_prior))

    def __iter__(self) -> Iterator[Edge]:
        return iter(self._recent)

    def __len__(self) -> int:
        return len(self._recent)

    def __getitem__(self, k: int | slice) -> Any:
        return list(self._recent)[k]

    def drop_recent(self) -> None:
        """Forget the recent edges (the counts and `summary` stay): the end of tracking."""
        self._recent.clear()

    def count(self, kind: str) -> int:
        """Edges of ``kind`` added so far."""
        return self._counts[kind]

    def summary(self, kind: str = "odometry") -> dict[str, float]:
        """Means over every edge of ``kind``: ``mean_inlier_ratio``, ``mean_iterations``, ``mean_rms_residual_px``;
        ``background_fits``: how many are the refit on the background (`TrackingQuality.background_fit`);
        ``moving_masks``: how many left a moving-object mask out (``cemnet2``), ``moving_masks_dropped``: how many had
        one kept by the gate that did not move the estimate (`TrackingQuality.mover_mask_dropped`);
        ``from_prediction``: how many are the refinement from the pair's prediction (`TrackingQuality.from_prior`:
        it fitted the images better, or the flow stage failed)."""
        n, inl, its, rms, n_rms, refits, masks, dropped, prior = self._sums.get(kind, np.zeros(9))
        nan = float("nan")
        return {"mean_inlier_ratio": inl / n if n else nan, "mean_iterations": its / n if n else nan,
                "mean_rms_residual_px": rms / n_rms if n_rms else nan, "background_fits": int(refits),
                "moving_masks": int(masks), "moving_masks_dropped": int(dropped), "from_prediction": int(prior)}


def motion_size(T_a_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (degrees) of the (4, 4) rigid motion ``T_a_b``."""
    return float(np.linalg.norm(T_a_b[:3, 3])), rotation_angle_deg(T_a_b[:3, :3])


def is_finite(odo: Odometry) -> bool:
    """True when the estimate and its covariance hold no NaN or inf (nothing non-finite enters the graph)."""
    return bool(np.all(np.isfinite(odo.T_ref_cur)) and np.all(np.isfinite(odo.cov_v_omega)))


def fail_if_not_finite(odo: Odometry) -> None:
    """Mark a successful estimate ``odo`` failed when it holds a NaN or inf (`is_finite`): it must not enter the graph."""
    if odo.quality.ok and not is_finite(odo):
        odo.quality.ok, odo.quality.reason = False, "non-finite estimate"
