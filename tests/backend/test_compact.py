"""Tests of `cemslam.backend.compact`: run-length index sets against a Python set."""

from __future__ import annotations

import numpy as np

from cemslam.backend.compact import IndexSet


def test_index_set_matches_a_python_set() -> None:
    rng = np.random.default_rng(0)
    ref: set[int] = set()
    ix = IndexSet()
    assert not ix and 0 not in ix
    for v in [*range(50), *rng.integers(0, 200, 300).tolist(), 10**12, 10**12 + 1]:
        ix.add(int(v))
        ref.add(int(v))
        assert len(ix) == len(ref)
    assert all((k in ix) == (k in ref) for k in range(-5, 260))
    assert 10**12 + 1 in ix and 10**12 + 2 not in ix and "1" not in ix
    assert len(ix._starts) < 60  # runs, not one entry per index

