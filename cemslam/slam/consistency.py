"""Consistency gate: every factor that would correct the front-end chain is first tested against it.

The raw chain of frame-to-frame motions carries its own uncertainty: the covariances of its edges, propagated
along it. A keyframe, model or loop factor between frames ``i`` and ``j`` measures the motion ``T_i_j`` the chain
also predicts; if the two disagree by more than both covariances together allow (the normalised squared error
``d^T (S_chain + C_factor)^-1 d`` over the chi-square(6) quantile ``gating.probability``), one of them is wrong,
and the chain is what the trajectory falls back to. Such a factor is rejected and counted (``report.json``
``gating``). Measured effect: docs/tuning/gating.md. The same comparison calibrates each kind's covariance
(`cemslam.slam.covariance_calibration`).

The chain's covariance is kept in the world frame of the raw chain, summed per frame, so the covariance between
any two frames whose sums were kept (keyframes, the latest frame) is one subtraction and one adjoint.
"""

from __future__ import annotations

import array
import bisect
import collections
import logging
import math
from typing import Any

import numpy as np

from cemslam.config import CALIBRATED_KINDS, GATED_KINDS, GatingConfig
from cemslam.geometry.lie import adjoint, se3_inv, se3_log
from cemslam.rows import Rows
from cemslam.slam.covariance_calibration import CHI2_6_MEDIAN, FactorCalibration

log = logging.getLogger(__name__)

__all__ = ["CHI2_6_MEDIAN", "GATED_KINDS", "ChainGate", "GatingConfig", "chi2_6_quantile"]

def chi2_6_quantile(probability: float) -> float:
    """The ``probability`` quantile of chi-square with 6 degrees of freedom (exact CDF, bisection).

    For even degrees of freedom the CDF is closed-form: ``1 - exp(-x/2) (1 + x/2 + (x/2)^2 / 2)`` for 6.
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability!r}")

    def cdf(x: float) -> float:
        h = 0.5 * x
        return 1.0 - math.exp(-h) * (1.0 + h + 0.5 * h * h)

    lo, hi = 0.0, 1.0
    while cdf(hi) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cdf(mid) < probability else (lo, mid)
    return 0.5 * (lo + hi)


_STATE = 16 + 36  # floats per kept frame: T_world_i (4, 4) and the summed covariance (6, 6)


class ChainGate:
    """The raw chain's propagated covariance and the chi-square test of factors against it.

    Feed every frame-to-frame motion in order (`advance`), keep the frames other factors may start from
    (`keep`), then ask `admit` before adding a factor between two kept frames (or a kept frame and the latest).
    """

    def __init__(self, config: GatingConfig) -> None:
        self.config = config
        self.max_nees = chi2_6_quantile(config.probability)
        self._frame = 0  # the latest frame of the chain
        self._T_world_cur = np.eye(4)  # the raw chain's pose of the latest frame
        self._sum = np.zeros((6, 6))  # world-frame covariance summed from frame 0 to the latest frame
        # The kept frames' states, one row each: T_world_i (16) then the summed covariance (36). In a long run
        # these are old keyframes that only a loop closure asks for again, so the full chunks wait in a file.
        self._kept_frames = array.array("q")  # increasing
        self._kept = Rows((_STATE,), np.float64, chunk_rows=256, spill=True)
        self._put(0, np.eye(4), np.zeros((6, 6)))
        self.checked: collections.Counter[str] = collections.Counter()
        self.rejected: collections.Counter[str] = collections.Counter()
        self._nees: dict[str, array.array[float]] = collections.defaultdict(lambda: array.array("d"))
        self.calibration = FactorCalibration(config.calibration_window, config.calibration_min_factors,
                                             config.max_scale)
        """Each factor kind's covariance scale from its disagreements with this chain."""

    @property
    def frame(self) -> int:
        """The latest frame of the chain."""
        return self._frame

    def advance(self, T_prev_cur: np.ndarray, cov_v_omega: np.ndarray) -> None:
        """Extend the chain by one frame.

        Args:
            T_prev_cur: (4, 4) the motion from the latest frame to the next (metres).
            cov_v_omega: (6, 6) its covariance over a right perturbation, ``[v, omega]``.
        """
        self._T_world_cur = self._T_world_cur @ T_prev_cur
        A = adjoint(self._T_world_cur)
        self._sum = self._sum + A @ cov_v_omega @ A.T
        self._frame += 1

    def keep(self, i: int) -> None:
        """Keep the latest frame ``i`` as a start of later factors (a keyframe)."""
        if i != self._frame:
            raise ValueError(f"only the latest frame {self._frame} can be kept, got {i}")
        self._put(i, self._T_world_cur, self._sum)

    def _put(self, i: int, T_world_i: np.ndarray, sum_i: np.ndarray) -> None:
        row = np.concatenate([T_world_i.ravel(), sum_i.ravel()])
        if self._kept_frames and self._kept_frames[-1] == i:  # (kept again: the same state)
            self._kept.set(len(self._kept) - 1, row)
        else:
            self._kept_frames.append(i)
            self._kept.extend(row[None])

    def _state(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        if i == self._frame:
            return self._T_world_cur, self._sum
        k = bisect.bisect_left(self._kept_frames, i)
        if k == len(self._kept_frames) or self._kept_frames[k] != i:
            return None
        row = self._kept.get(k, k + 1)[0]
        return row[:16].reshape(4, 4), row[16:].reshape(6, 6)

    def chain(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The chain's ``T_i_j`` (4, 4) and its covariance (6, 6, right perturbation, ``[v, omega]``) for
        ``i < j``, both kept or the latest frame; None when one of them is not known."""
        a, b = self._state(i), self._state(j)
        if a is None or b is None or not i < j:
            return None
        (T_world_i, sum_i), (T_world_j, sum_j) = a, b
        A = adjoint(se3_inv(T_world_j))
        return se3_inv(T_world_i) @ T_world_j, A @ (sum_j - sum_i) @ A.T

    def _disagreement(self, i: int, j: int, T_i_j: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """``(d, S)``: the twist (6,) ``log(T_i_j^-1 T_chain)`` by which the factor misses the chain, and the chain's
        covariance (6, 6); None when the chain between ``i`` and ``j`` is not known."""
        ch = self.chain(i, j)
        if ch is None:
            return None
        T_chain, S = ch
        return se3_log(se3_inv(T_i_j) @ T_chain), S

    def nees(self, i: int, j: int, T_i_j: np.ndarray, cov_v_omega: np.ndarray) -> float | None:
        """Normalised squared disagreement of the factor ``T_i_j`` (covariance (6, 6), ``[v, omega]``) with the
        chain, or None when the chain between ``i`` and ``j`` is not known (or the sum is singular)."""
        dis = self._disagreement(i, j, T_i_j)
        if dis is None:
            return None
        d, S = dis
        try:
            return float(d @ np.linalg.solve(S + cov_v_omega, d))
        except np.linalg.LinAlgError:
            return None

    def scale(self, kind: str) -> float:
        """The calibrated factor on the covariances of ``kind`` (`FactorCalibration.scale` for the kinds in
        `CALIBRATED_KINDS`; 1 for the others and with ``gating.calibrate`` off)."""
        return self.calibration.scale(kind) if self.config.calibrate and kind in CALIBRATED_KINDS else 1.0

    def admit(self, kind: str, i: int, j: int, T_i_j: np.ndarray, cov_v_omega: np.ndarray) -> np.ndarray | None:
        """The covariance the factor of ``kind`` between ``i`` and ``j`` enters the graph with (its own times the
        calibrated `scale`), or None when the chain rules it out (kinds in ``gating.kinds``).

        Every factor whose chain is known is compared with it: it calibrates its kind for the factors after it.
        """
        cov = cov_v_omega * self.scale(kind)
        dis = self._disagreement(i, j, T_i_j)
        if dis is None:
            return cov
        d, S = dis
        if self.config.calibrate and kind in CALIBRATED_KINDS:
            self.calibration.observe(kind, d, S, cov_v_omega)
        if not self.config.enabled or kind not in self.config.kinds:
            return cov
        try:
            value = float(d @ np.linalg.solve(S + cov, d))
        except np.linalg.LinAlgError:
            return cov
        self.checked[kind] += 1
        self._nees[kind].append(value)
        if value > self.max_nees:
            self.rejected[kind] += 1
            log.info("%s factor %d -> %d rejected: disagrees with the front-end chain (NEES %.1f > %.1f)",
                     kind, i, j, value, self.max_nees)
            return None
        return cov

    def report(self) -> dict[str, Any]:
        """What the gate did (for ``report.json``): the threshold, factors tested and rejected per kind, the median
        normalised disagreement per kind."""
        calibration = self.calibration.report() if self.config.calibrate else {}
        return {"enabled": self.config.enabled, "max_nees": self.max_nees, "checked": dict(self.checked),
                "rejected": dict(self.rejected),
                "median_nees": {k: float(np.median(v)) for k, v in self._nees.items() if v},
                "scale": {k: v["scale"] for k, v in calibration.items()}, "calibration": calibration}
