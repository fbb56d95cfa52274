"""Growing arrays kept in fixed-size chunks, optionally spilled to an unnamed temporary file (`Rows`).

On long runs a Python object (or a NumPy array) per frame would dominate the memory; a `Rows` store keeps a few
bytes per row, and with ``spill`` only its newest chunks in memory: the pose graph's marginalised segments, the
tracker's per-frame poses and the consistency gate's per-keyframe states live in them.
"""

from __future__ import annotations

import logging
import tempfile
from typing import IO

import numpy as np

log = logging.getLogger(__name__)


class Rows:
    """A growing (n, *row_shape) array kept in fixed-size chunks: appending never copies what is stored and
    adds no Python object per row (a doubling buffer would briefly hold the old and the new copy).

    With ``spill`` a chunk that is full (and ``keep_chunks`` newer ones are started) is written to an unnamed
    temporary file (deleted when the store is) and dropped from memory; `get` reads such chunks back, one at a time
    (the last one read is kept), and `set` writes through. Memory then stays at about ``keep_chunks + 2`` chunks
    whatever the number of rows: for data mostly written once and read back at the end.
    """

    def __init__(self, row_shape: tuple[int, ...], dtype: type | np.dtype, chunk_rows: int = 4096,
                 spill: bool = False, keep_chunks: int = 0) -> None:
        if chunk_rows < 1 or keep_chunks < 0:
            raise ValueError(f"chunk_rows must be >= 1 and keep_chunks >= 0, got {chunk_rows}, {keep_chunks}")
        self._keep = keep_chunks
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
            self._file.seek(k * self._chunk_nbytes())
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
            nbytes = self._chunk_nbytes()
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
            if self._spill and off + m == self._chunk and k - self._keep >= 0:
                self._spill_full(k - self._keep)
        return start

    def set(self, i: int, row: np.ndarray) -> None:
        """Overwrite row ``i`` (0 <= i < len; in the file too when its chunk is spilled)."""
        if not 0 <= i < self._n:
            raise IndexError(f"row {i} out of range [0, {self._n})")
        k, off = divmod(i, self._chunk)
        chunk = self._chunks[k]
        if chunk is not None:
            chunk[off] = row
            return
        value = np.asarray(row, dtype=self._dtype).reshape(self._row_shape)
        assert self._file is not None
        self._file.seek(k * self._chunk_nbytes() + off * value.nbytes)
        self._file.write(value.tobytes())
        if self._cached is not None and self._cached[0] == k:
            self._cached = None

    def _chunk_nbytes(self) -> int:
        return self._chunk * self._dtype.itemsize * int(np.prod(self._row_shape, dtype=np.int64))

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

