"""Snippet ATE: the short-window ATE of Zhou et al. 2017 (SfMLearner) used to compare learned odometry on KITTI.

Protocol (as SfMLearner's ``kitti_eval``: ``compute_ate`` in ``pose_evaluation_utils.py`` on the 5-frame
snippets that ``test_kitti_pose.py`` writes, each expressed in the frame of its first camera):

* Windows: every ``n`` consecutive associated poses ``i, ..., i + n - 1`` (stride 1, all windows).
* Each window of the estimate and of the ground truth is expressed in the frame of its first camera:
  ``q_k = R_i^T (t_k - t_i)`` (metres), so the first poses coincide in position and orientation; there is
  no rotational alignment beyond that.
* Scale only, least squares about the first frame: ``s = sum_k <g_k, q_k> / sum_k |q_k|^2`` (``s = 0`` when
  the estimate does not move in the window); errors ``e_k = s q_k - g_k``.
* Per window: ``rmse = sqrt(mean_k |e_k|^2)`` over the ``n`` poses (the first one included, its error is 0).
  SfMLearner's script reports ``sqrt(sum_k |e_k|^2) / n`` under the name "ATE", i.e. ``rmse / sqrt(n)``;
  that value is reported as ``sfmlearner`` (the one to compare with published tables), ``rmse`` is the
  plain root mean square.
* Summary: mean and standard deviation (population, ``ddof=0``, as ``np.std``) over the windows.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cemslam.errors import TrajectoryError
from cemslam.geometry.trajectory import Trajectory
from cemslam.io.association import associate

logger = logging.getLogger(__name__)


@dataclass
class SnippetAteResult:
    """Snippet ATE of an estimate (see the module docstring).

    Attributes:
        n: poses per window.
        rmse_m: (W,) per-window RMSE of the position errors, metres.
        scales: (W,) per-window scale ``s`` applied to the estimate.
        start_indices: (W,) index into the associated poses of each window's first pose.
    """

    n: int
    rmse_m: np.ndarray
    scales: np.ndarray
    start_indices: np.ndarray

    @property
    def sfmlearner_m(self) -> np.ndarray:
        """(W,) SfMLearner's per-window value ``sqrt(sum |e|^2) / n = rmse / sqrt(n)``, metres."""
        return self.rmse_m / math.sqrt(self.n)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary: ``{"n", "n_windows", "unit": "m", "rmse": {"mean", "std"},
        "sfmlearner": {"mean", "std"}}``."""
        return {
            "n": self.n,
            "n_windows": int(self.rmse_m.size),
            "unit": "m",
            "rmse": {"mean": float(np.mean(self.rmse_m)), "std": float(np.std(self.rmse_m))},
            "sfmlearner": {"mean": float(np.mean(self.sfmlearner_m)), "std": float(np.std(self.sfmlearner_m))},
        }


def _in_first_frame(T_world_cam: np.ndarray, starts: np.ndarray, n: int) -> np.ndarray:
    """(W, n, 3) positions of the windows ``starts[w] + 0..n-1`` of (K, 4, 4) poses, each in its first camera's
    frame, metres."""
    idx = starts[:, None] + np.arange(n)[None, :]
    t = T_world_cam[:, :3, 3]
    R0 = T_world_cam[starts, :3, :3]
    return np.einsum("wji,wkj->wki", R0, t[idx] - t[starts][:, None, :])


def snippet_ate(est: Trajectory, gt: Trajectory, n: int = 5, max_diff_s: float = 0.02) -> SnippetAteResult:
    """Snippet ATE of ``est`` against ``gt`` over all windows of ``n`` consecutive associated poses.

    Args:
        est: estimated trajectory.
        gt: ground-truth trajectory.
        n: poses per window (SfMLearner: 5 on KITTI odometry).
        max_diff_s: timestamp association tolerance, seconds.

    Returns:
        The `SnippetAteResult` (metres).

    Raises:
        ValueError: ``n < 2``.
        TrajectoryError: fewer than ``n`` poses associate.
    """
    if n < 2:
        raise ValueError(f"snippet length must be at least 2, got {n}")
    idx_est, idx_gt = associate(est.timestamps_s, gt.timestamps_s, max_diff_s)
    k = idx_est.size
    if k < n:
        raise TrajectoryError(f"snippet ATE: only {k} of {len(est)} estimated poses associate with the ground truth "
                              f"within {max_diff_s} s, fewer than the snippet length {n}")
    starts = np.arange(k - n + 1)
    q = _in_first_frame(est.T_world_cam[idx_est], starts, n)
    g = _in_first_frame(gt.T_world_cam[idx_gt], starts, n)
    qq = np.einsum("wki,wki->w", q, q)
    gq = np.einsum("wki,wki->w", g, q)
    scales = np.divide(gq, qq, out=np.zeros_like(gq), where=qq > 0)
    err = scales[:, None, None] * q - g
    rmse = np.sqrt(np.mean(np.sum(err**2, axis=2), axis=1))
    logger.debug("snippet ATE (n=%d) over %d windows: mean rmse %.6f m", n, starts.size, float(np.mean(rmse)))
    return SnippetAteResult(n=n, rmse_m=rmse, scales=scales, start_indices=starts)
