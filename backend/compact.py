"""Compact containers of the pose graph's bookkeeping: index sets as runs, growing arrays in chunks.

On long runs a Python object per frame dominates the memory of the back end; these keep a few bytes per frame,
and `Rows` with ``spill`` keeps only its newest chunk in memory (the full ones go to an unnamed temporary file).
"""

from __future__ import annotations

import bisect
import logging
import tempfile
from typing import IO

import numpy as np

log = logging.getLogger(__name__)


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


class Rows:
    """A growing (n, *row_shape) array kept in fixed-size chunks: appending never copies what is stored and
    adds no Python object per row (a doubling buffer would briefly hold the old and the new copy).

    With ``spill`` a chunk that is full is written to an unnamed temporary file (deleted when the store is) and
    dropped from memory; `get` reads such chunks back, one at a time (the last one read is kept). Memory then stays
    at about two chunks whatever the number of rows: for data written once and read back at the end.
    """

    def __init__(self, row_shape: tuple[int, ...], dtype: type | np.dtype, chunk_rows: int = 4096,
                 spill: bool = False) -> None:
        self._row_shape = row_shape
        self._dtype = np.dtype(dtype)
        self._chunk = chunk_rows
        self._chunks: list[np.ndarray | None] = []  # None: spilled (chunk k is at byte k * chunk bytes of the file)
        self._n = 0
        self._spill = spill
        self._file: IO[bytes] | None = None
        self._cached: tuple[int, np.ndarray] | None = None  # (k, chunk k read back)

    @property
    def in_memory(self) -> int:
        """Chunks held in memory (the spilled ones are not)."""
        return sum(c is not None for c in self._chunks)

    def _spill_full(self, k: int) -> None:
        """Write full chunk ``k`` to the temporary file and drop it."""
        chunk = self._chunks[k]
        assert chunk is not None
        try:
            if self._file is None:
                self._file = tempfile.TemporaryFile(prefix="cemslam-rows-")
            self._file.seek(k * chunk.nbytes)
            self._file.write(chunk.tobytes())
            self._file.flush()
        except OSError as e:  # no usable temporary directory (or it is full): keep the rows in memory
            log.warning("cannot spill rows to a temporary file (%s): keeping them in memory", e)
            self._spill = False
            return
        self._chunks[k] = None

    def _chunk_at(self, k: int) -> np.ndarray:
        chunk = self._chunks[k]
        if chunk is not None:
            return chunk
        if self._cached is None or self._cached[0] != k:
            assert self._file is not None
            nbytes = self._chunk * self._dtype.itemsize * int(np.prod(self._row_shape, dtype=np.int64))
            self._file.seek(k * nbytes)
            data = self._file.read(nbytes)
            self._cached = (k, np.frombuffer(data, dtype=self._dtype).reshape(self._chunk, *self._row_shape))
        return self._cached[1]

    def __len__(self) -> int:
        return self._n

    def extend(self, rows: np.ndarray) -> int:
        """Append ``rows`` (m, *row_shape) (cast to the store's dtype); returns the index of the first."""
        start = self._n
        done = 0
        while done < len(rows):
            k, off = divmod(self._n, self._chunk)
            if k == len(self._chunks):
                self._chunks.append(np.empty((self._chunk, *self._row_shape), dtype=self._dtype))
            m = min(self._chunk - off, len(rows) - done)
            chunk = self._chunks[k]
            assert chunk is not None  # (only full chunks are spilled)
            chunk[off : off + m] = rows[done : done + m]
            done += m
            self._n += m
            if self._spill and off + m == self._chunk:
                self._spill_full(k)
        return start

    def get(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` as one (stop - start, *row_shape) array (a view when they lie in one chunk)."""
        parts = []
        while start < stop:
            k, off = divmod(start, self._chunk)
            m = min(self._chunk - off, stop - start)
            parts.append(self._chunk_at(k)[off : off + m])
            start += m
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts) if parts else np.empty((0, *self._row_shape), dtype=self._dtype)

