"""Tests of `cemslam.rows`: chunked rows against plain numpy, spilled to a temporary file and back."""

from __future__ import annotations

import tempfile

import numpy as np
import pytest

from cemslam.rows import Rows


def test_rows_spanning_chunks_come_back_in_order() -> None:
    rows = Rows((2,), np.int64, chunk_rows=3)
    assert len(rows) == 0 and rows.get(0, 0).shape == (0, 2)
    assert rows.extend(np.arange(10).reshape(5, 2)) == 0
    assert rows.extend(np.arange(10, 16).reshape(3, 2)) == 5
    assert np.array_equal(rows.get(1, 7), np.arange(2, 14).reshape(6, 2))
    assert rows.get(4, 4).shape == (0, 2) and len(rows) == 8
    assert len(rows._chunks) == 3  # 8 rows in chunks of 3


def test_rows_cast_to_their_dtype_and_view_within_a_chunk() -> None:
    rows = Rows((3,), np.float32, chunk_rows=4)
    rows.extend(np.full((2, 3), 1.0 / 3.0))
    got = rows.get(0, 2)
    assert got.dtype == np.float32 and np.array_equal(got, np.full((2, 3), np.float32(1.0 / 3.0)))
    assert got.base is rows._chunks[0]  # one chunk: a view, no copy


def test_spilled_rows_come_back_from_the_file_and_leave_memory() -> None:
    ref = np.arange(60, dtype=np.float64).reshape(20, 3)
    rows = Rows((3,), np.float64, chunk_rows=4, spill=True)
    for start in range(0, 20, 3):  # appends that straddle chunk ends
        rows.extend(ref[start : start + 3])
    assert len(rows) == 20 and rows.in_memory == 0  # 5 chunks, all full, all spilled
    assert np.array_equal(rows.get(0, 20), ref)
    for a, b in [(0, 4), (3, 9), (17, 20), (5, 6), (8, 8)]:
        assert np.array_equal(rows.get(a, b), ref[a:b])
    plain = Rows((3,), np.float64, chunk_rows=4)
    plain.extend(ref)
    assert plain.in_memory == 5 and np.array_equal(plain.get(0, 20), ref)


def test_spill_falls_back_to_memory_without_a_temporary_directory(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_file(*args: object, **kwargs: object) -> None:
        raise OSError("read-only file system")

    monkeypatch.setattr(tempfile, "TemporaryFile", no_file)
    rows = Rows((), np.int64, chunk_rows=2, spill=True)
    rows.extend(np.arange(7))
    assert rows.in_memory == 4 and np.array_equal(rows.get(0, 7), np.arange(7))


def test_kept_chunks_stay_in_memory_and_set_writes_through_the_file() -> None:
    ref = np.arange(26, dtype=np.int64)
    rows = Rows((), np.int64, chunk_rows=4, spill=True, keep_chunks=1)
    rows.extend(ref[:20])
    assert rows.in_memory == 1  # chunks 0-3 spilled, chunk 4 (full) kept while it is the newest full one
    rows.extend(ref[20:])
    assert rows.in_memory == 2  # chunk 4 spilled too; chunk 5 kept, chunk 6 being filled
    assert rows.get(12, 14)[1] == 13  # (chunk 3 read back and cached)
    for i, v in [(1, -1), (13, -13), (21, -21), (25, -25)]:  # spilled, spilled and cached, kept, being filled
        rows.set(i, np.int64(v))
        ref[i] = v
    assert rows.get(13, 14)[0] == -13  # the cached chunk is not served stale
    assert np.array_equal(rows.get(0, 26), ref)
    with pytest.raises(IndexError):
        rows.set(26, np.int64(0))
    with pytest.raises(ValueError):
        Rows((), np.int64, chunk_rows=0)
