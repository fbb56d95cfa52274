"""Compact containers of the pose graph's bookkeeping: index sets as runs (the chunked arrays are `cemslam.rows`).

On long runs a Python object per frame dominates the memory of the back end; these keep a few bytes per frame.
"""

from __future__ import annotations

import bisect

import numpy as np


class IndexSet:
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
