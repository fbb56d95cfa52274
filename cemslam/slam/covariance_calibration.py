"""Covariance calibration: each redundant factor kind's covariance scale, measured on the run itself.

A keyframe or model factor between frames ``i`` and ``j`` measures the motion the front-end chain also
predicts. Their disagreement ``d`` (a twist) with the chain's propagated covariance ``S`` and the factor's own
``C`` gives, over the kind's last ``window`` factors, the ratio

    ``r = median(d^T (S + C)^-1 d) / median of chi-square(6)``

which is 1 when both covariances are right and the two errors independent. It is read two ways:

* ``r > 1``: the two are more certain than their disagreement allows. That is proven whatever the errors'
  correlation, and the factor's covariance is scaled by the ``s >= 1`` for which the median becomes that of
  chi-square(6) (`independent_scale`).
* ``r < 1``: they agree better than independent errors would. On real recordings this is shared error, not an
  over-cautious factor (a keyframe edge and the frame edges it spans see the same images; the model is fused at
  the chain's poses; docs/tuning/calibration.md compares it with ground truth). A factor that repeats the chain's
  error holds only a share ``r`` of new information; entered as an independent factor, its covariance is divided by
  that share. (For equal covariances, the best linear estimate of two correlated measurements weights the factor
  as ``(2 - r) / r`` times its covariance; ``1 / r`` is the simpler first-order form.)

So the scale is ``independent_scale`` when ``r > 1`` and ``1 / r`` otherwise, within ``[1, max_scale]``: never
more certain than the factor says. A kind with fewer than ``min_factors`` of its own uses the records of every kind
together (the keyframe edges, one per frame, come first), and scale 1 before any kind has that many.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np

CHI2_6_MEDIAN = 5.348
"""The median of chi-square(6): what a calibrated factor's normalised squared error has half the time."""


def _nees(d: np.ndarray, S: np.ndarray, C: np.ndarray, s: float) -> np.ndarray:
    """(n,) ``d_k^T (S_k + s C_k)^-1 d_k`` for stacked ``d`` (n, 6), ``S`` and ``C`` (n, 6, 6)."""
    return np.einsum("ni,ni->n", d, np.linalg.solve(S + s * C, d[..., None])[..., 0])


def disagreement_ratio(d: np.ndarray, S: np.ndarray, C: np.ndarray) -> float:
    """``r``: the median of ``d^T (S + C)^-1 d`` over the median of chi-square(6).

    Args:
        d: (n, 6) disagreements of the factors with the chain, ``[v (m), omega (rad)]``;
        S, C: (n, 6, 6) the chain's and the factors' covariances in the same order.
    """
    return float(np.median(_nees(d, S, C, 1.0))) / CHI2_6_MEDIAN


def independent_scale(d: np.ndarray, S: np.ndarray, C: np.ndarray, lo: float, hi: float) -> float:
    """The ``s`` in ``[lo, hi]`` for which the median of ``d^T (S + s C)^-1 d`` is the median of chi-square(6).

    The factors' over- (``s > 1``) or under-confidence (``s < 1``) when their errors are independent of the chain's
    and the chain's covariance ``S`` is right. Shapes as in `disagreement_ratio`.
    """
    if not 0.0 < lo <= hi:
        raise ValueError(f"need 0 < lo <= hi, got lo={lo!r}, hi={hi!r}")

    def median(s: float) -> float:
        return float(np.median(_nees(d, S, C, s)))

    if median(lo) <= CHI2_6_MEDIAN:
        return lo
    if median(hi) >= CHI2_6_MEDIAN:
        return hi
    for _ in range(40):  # bisection in log s (the median falls with s)
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if median(mid) > CHI2_6_MEDIAN else (lo, mid)
    return math.sqrt(lo * hi)


class FactorCalibration:
    """Per-kind covariance scales from the factors' disagreements with the front-end chain (see the module).

    `observe` each factor as it is tested, read `scale` for the covariance the next factor of a kind enters the
    graph with. Only the last ``window`` factors of each kind are kept (bounded memory, and a scale that follows
    the recording).
    """

    def __init__(self, window: int = 50, min_factors: int = 5, max_scale: float = 100.0) -> None:
        if window < 1 or min_factors < 1:
            raise ValueError(f"window and min_factors must be >= 1, got {window!r}, {min_factors!r}")
        if not max_scale >= 1.0:
            raise ValueError(f"max_scale must be >= 1, got {max_scale!r}")
        self.window = window
        self.min_factors = min_factors
        self.max_scale = max_scale
        self._records: dict[str, collections.deque[tuple[np.ndarray, np.ndarray, np.ndarray]]] = (
            collections.defaultdict(lambda: collections.deque(maxlen=window)))
        self._counts: collections.Counter[str] = collections.Counter()
        self._scale: dict[str, float] = {}
        self._ratio: dict[str, float] = {}
        self._pooled: tuple[float, float] | None = None  # (ratio, scale) over every kind's records
        self._stale: set[str] = set()  # kinds observed since their estimate
        self._pooled_stale = False

    def observe(self, kind: str, d: np.ndarray, S: np.ndarray, C: np.ndarray) -> None:
        """Record one factor of ``kind``: disagreement ``d`` (6,) ``[v, omega]`` with the chain, the chain's
        covariance ``S`` (6, 6) over the same frames and the factor's own covariance ``C`` (6, 6)."""
        d, S, C = (np.asarray(a, dtype=np.float64) for a in (d, S, C))
        if d.shape != (6,) or S.shape != (6, 6) or C.shape != (6, 6):
            raise ValueError(f"need d (6,), S and C (6, 6); got {d.shape}, {S.shape}, {C.shape}")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(S)) and np.all(np.isfinite(C))):
            return  # (a factor the chain cannot be compared with says nothing about the kind)
        self._records[kind].append((d, S, C))
        self._counts[kind] += 1
        self._stale.add(kind)  # (estimated when next asked for: one estimate per factor, not two)
        self._pooled_stale = True

    def _estimate(self, records: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[float, float]:
        d = np.stack([r[0] for r in records])
        S = np.stack([r[1] for r in records])
        C = np.stack([r[2] for r in records])
        try:
            r = disagreement_ratio(d, S, C)
            s = independent_scale(d, S, C, 1.0, self.max_scale) if r > 1.0 else 1.0 / max(r, 1e-12)
        except np.linalg.LinAlgError:
            return 1.0, 1.0
        return r, min(max(s, 1.0), self.max_scale)

    def _refresh(self, kind: str) -> None:
        if kind in self._stale:
            self._stale.discard(kind)
            if len(self._records[kind]) >= self.min_factors:
                self._ratio[kind], self._scale[kind] = self._estimate(list(self._records[kind]))

    def scale(self, kind: str) -> float:
        """The factor on the covariances of ``kind`` (its own estimate, else the pooled one, else 1)."""
        self._refresh(kind)
        if kind in self._scale:
            return self._scale[kind]
        if self._pooled_stale:
            self._pooled_stale = False
            pooled = [r for recs in self._records.values() for r in recs]
            if len(pooled) >= self.min_factors:
                self._pooled = self._estimate(pooled)
        return self._pooled[1] if self._pooled is not None else 1.0

    def report(self) -> dict[str, Any]:
        """Per kind observed: factors seen, the disagreement ratio ``r`` (None while it borrows the pooled scale)
        and the scale in use (for ``report.json``)."""
        scales = {k: self.scale(k) for k in self._counts}  # (brings every estimate up to date)
        return {k: {"n": int(n), "ratio": self._ratio.get(k), "scale": scales[k]} for k, n in self._counts.items()}
