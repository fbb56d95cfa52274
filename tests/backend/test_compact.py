"""Tests of `cemslam.backend.compact`: run-length index sets against a Python set, pose maps against a dict."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.compact import IndexSet, PoseMap
from cemslam.geometry.lie import se3_exp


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



def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([se3_exp(rng.normal(size=6)) for _ in range(n)])


def test_pose_map_is_the_dict_it_was_built_from() -> None:
    T = _poses(5)
    d = {7: T[0], 2: T[1], 40: T[2], 3: T[3], 0: T[4]}
    m = PoseMap.from_dict(d)
    assert list(m) == sorted(d) and len(m) == 5
    for k, v in d.items():
        assert k in m and np.array_equal(m[k], v)
    assert 1 not in m and -1 not in m and "2" not in m and True not in m
    with pytest.raises(KeyError):
        m[1]
    assert dict(m.items()).keys() == d.keys()
    assert len(PoseMap.from_dict({})) == 0


def test_pose_map_dense_is_the_array_itself_for_indices_zero_to_n() -> None:
    T = _poses(4, seed=2)
    m = PoseMap(np.arange(4), T)
    assert m.dense(4) is m.array
    sparse = PoseMap(np.array([0, 1, 3]), T[:3])
    with pytest.raises(KeyError):
        sparse.dense(4)
    np.testing.assert_array_equal(sparse.dense(2), T[:2])
    assert sparse.dense(0).shape == (0, 4, 4)


def test_pose_map_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="increasing"):
        PoseMap(np.array([0, 2, 1]), _poses(3))
    with pytest.raises(ValueError, match="increasing"):
        PoseMap(np.array([1, 1]), _poses(2))
    with pytest.raises(ValueError, match=r"\(M, 4, 4\)"):
        PoseMap(np.array([0, 1]), _poses(3))
