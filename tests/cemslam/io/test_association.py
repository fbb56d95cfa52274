"""Tests for cemslam.io.association.associate: known answers and TUM associate.py semantics on real index files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cemslam.io.association import associate


def _pairs(idx_a: np.ndarray, idx_b: np.ndarray) -> list[tuple[int, int]]:
    """Matches as a list of (i, j) tuples."""
    return list(zip(idx_a.tolist(), idx_b.tolist(), strict=True))


def _reference_associate(a: list[float], b: list[float], max_diff: float) -> list[tuple[int, int]]:
    """TUM associate.py re-implemented on indices: all pairs with |a-b| < max_diff, sorted by difference,
    taken greedily, each timestamp used once; result sorted by a."""
    candidates = [(abs(ta - tb), i, j) for i, ta in enumerate(a) for j, tb in enumerate(b) if abs(ta - tb) < max_diff]
    candidates.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    matches = []
    for _, i, j in candidates:
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        matches.append((i, j))
    matches.sort(key=lambda m: a[m[0]])
    return matches


def _read_stamps(path: Path) -> list[float]:
    """Timestamps of a TUM list file."""
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            out.append(float(line.split()[0]))
    return out


def test_hand_made_nearest_first() -> None:
    """Nearest pair wins even when it is not the first in time; each timestamp used once."""
    a = np.array([1.00, 1.10, 1.20, 2.00])
    b = np.array([1.015, 1.105, 1.119, 3.00])
    # Candidates (< 0.02): (0,0) 0.015, (1,1) 0.005, (1,2) 0.019, (2,2) 0.081 no.
    # Greedy: (1,1) then (0,0); (1,2) blocked because a[1] is used; a[2], a[3], b[3] unmatched.
    ia, ib = associate(a, b, 0.02)
    assert ia.dtype == np.int64 and ib.dtype == np.int64
    assert _pairs(ia, ib) == [(0, 0), (1, 1)]


def test_greedy_conflict_takes_closest() -> None:
    """Two a's competing for one b: the closer one gets it, the other takes its second choice."""
    a = np.array([10.000, 10.008])
    b = np.array([10.010, 9.990])
    # |a0-b0| = 0.010, |a1-b0| = 0.002, |a0-b1| = 0.010, |a1-b1| = 0.018.
    ia, ib = associate(a, b, 0.02)
    assert _pairs(ia, ib) == [(0, 1), (1, 0)]


def test_strict_less_than_max_diff() -> None:
    """A difference equal to max_diff is rejected; just below is accepted."""
    a = np.array([0.0, 10.0])
    b = np.array([0.5, 10.0 + 0.4999])
    ia, ib = associate(a, b, 0.5)
    assert _pairs(ia, ib) == [(1, 1)]
    ia, ib = associate(np.array([1.0]), np.array([1.25]), 0.25)  # exactly representable: |diff| == 0.25
    assert ia.size == 0 and ib.size == 0


def test_unsorted_inputs_and_result_sorted_by_a() -> None:
    """Inputs need not be sorted; indices refer to the original order and are sorted by t_a."""
    a = np.array([3.0, 1.0, 2.0])
    b = np.array([2.001, 3.002, 0.999])
    ia, ib = associate(a, b, 0.02)
    assert _pairs(ia, ib) == [(1, 2), (2, 0), (0, 1)]
    assert np.all(np.diff(a[ia]) > 0)


def test_no_match_far_apart() -> None:
    """Nothing within max_diff gives empty int arrays."""
    ia, ib = associate(np.array([0.0, 1.0]), np.array([5.0, 6.0]), 0.02)
    assert ia.size == 0 and ib.size == 0


@pytest.mark.parametrize(
    ("a", "b"),
    [(np.array([]), np.array([1.0, 2.0])), (np.array([1.0]), np.array([])), (np.array([]), np.array([]))],
)
def test_empty_inputs(a: np.ndarray, b: np.ndarray) -> None:
    """Empty input gives empty int64 outputs."""
    ia, ib = associate(a, b)
    assert ia.shape == (0,) and ib.shape == (0,)
    assert ia.dtype == np.int64 and ib.dtype == np.int64


def test_random_against_reference() -> None:
    """Random jittered streams with duplicates-close timestamps: identical to the O(N*M) reference."""
    rng = np.random.default_rng(42)
    for trial in range(20):
        a = np.sort(rng.uniform(0, 2, size=rng.integers(1, 60)))
        b = rng.uniform(0, 2, size=rng.integers(1, 60))
        max_diff = [0.005, 0.02, 0.1][trial % 3]
        ia, ib = associate(a, b, max_diff)
        assert _pairs(ia, ib) == _reference_associate(a.tolist(), b.tolist(), max_diff)


@pytest.mark.needs_data("tum_fr1_xyz_index")
def test_real_tum_fr1_xyz_matches_reference(shared_data: Path) -> None:
    """rgb.txt vs depth.txt of fr1/xyz: the same matches as TUM associate.py (max difference 0.02 s)."""
    tum_index = shared_data / "tum_fr1_xyz_index"
    a = _read_stamps(tum_index / "rgb.txt")
    b = _read_stamps(tum_index / "depth.txt")
    assert len(a) == 798 and len(b) == 798
    ref = _reference_associate(a, b, 0.02)
    ia, ib = associate(np.array(a), np.array(b), 0.02)
    got = _pairs(ia, ib)
    assert len(got) > 700
    assert got == ref
    diffs = np.abs(np.array(a)[ia] - np.array(b)[ib])
    assert diffs.max() < 0.02
    # Also in the other direction (depth as the first list), sorted by depth time.
    ib2, ia2 = associate(np.array(b), np.array(a), 0.02)
    assert sorted(_pairs(ia2, ib2)) == sorted(ref)
