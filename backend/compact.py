"""Compact containers of the pose graph's bookkeeping: index sets as runs, poses by index in one array (the
chunked arrays are `cemslam.rows`).

On long runs a Python object per frame dominates the memory of the back end; these keep a few bytes per frame.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterator, Mapping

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


class PoseMap(Mapping[int, np.ndarray]):
    """Pose index -> (4, 4) ``T_world_cam``, held as one sorted (M,) index array and one (M, 4, 4) array
    (a dict of M arrays costs ~350 bytes per pose). Read-only mapping; an item is a view into `array`."""

    def __init__(self, indices: np.ndarray, T_world_cam: np.ndarray) -> None:
        """``indices``: (M,) strictly increasing non-negative ints; ``T_world_cam``: (M, 4, 4) float64."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.ndim != 1 or T_world_cam.shape != (len(indices), 4, 4):
            raise ValueError(f"need (M,) indices and (M, 4, 4) poses, got {indices.shape} and {T_world_cam.shape}")
        if len(indices) > 1 and not np.all(np.diff(indices) > 0):
            raise ValueError("pose indices must be strictly increasing")
        self.indices = indices
        self.array = np.asarray(T_world_cam, dtype=np.float64)

    @classmethod
    def from_dict(cls, T_world_cam: Mapping[int, np.ndarray]) -> PoseMap:
        """From ``{index: (4, 4)}``."""
        keys = sorted(T_world_cam)
        T = np.stack([T_world_cam[k] for k in keys]) if keys else np.empty((0, 4, 4))
        return cls(np.array(keys, dtype=np.int64), T)

    def _position(self, idx: object) -> int:
        if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)):
            return -1
        k = int(np.searchsorted(self.indices, idx))
        return k if k < len(self.indices) and self.indices[k] == idx else -1

    def __getitem__(self, idx: int) -> np.ndarray:
        k = self._position(idx)
        if k < 0:
            raise KeyError(idx)
        return self.array[k]

    def __contains__(self, idx: object) -> bool:
        return self._position(idx) >= 0

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices.tolist())

    def __len__(self) -> int:
        return len(self.indices)

    def dense(self, n: int) -> np.ndarray:
        """(n, 4, 4) poses of indices 0 .. n - 1 (`array` itself when those are exactly the indices held).

        Raises:
            KeyError: one of them is missing.
        """
        if len(self.indices) == n and (n == 0 or (self.indices[0] == 0 and self.indices[-1] == n - 1)):
            return self.array
        return np.stack([self[i] for i in range(n)]) if n else np.empty((0, 4, 4))
