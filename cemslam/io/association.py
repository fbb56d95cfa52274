"""Timestamp association with the semantics of the TUM benchmark's ``associate.py``.

Every pair ``(a, b)`` with ``|t_a - t_b| < max_diff_s`` is a candidate; candidates are taken greedily in
order of increasing time difference, each timestamp used at most once; the result is sorted by ``t_a``.
"""

from __future__ import annotations

import numpy as np


def associate(
    timestamps_a_s: np.ndarray, timestamps_b_s: np.ndarray, max_diff_s: float = 0.02
) -> tuple[np.ndarray, np.ndarray]:
    """Match two timestamp lists one-to-one, nearest first.

    Args:
        timestamps_a_s: (N,) seconds.
        timestamps_b_s: (M,) seconds.
        max_diff_s: largest accepted difference, seconds (strictly less than, as ``associate.py``).

    Returns:
        ``(idx_a, idx_b)``: (K,) int arrays of matched indices, sorted by ``timestamps_a_s[idx_a]``.
    """
    a = np.asarray(timestamps_a_s, dtype=np.float64).reshape(-1)
    b = np.asarray(timestamps_b_s, dtype=np.float64).reshape(-1)
    if a.size == 0 or b.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order_b = np.argsort(b, kind="stable")
    b_sorted = b[order_b]
    # Candidate pairs: for each a, the b's inside the window (found via searchsorted, no N*M matrix).
    lo = np.searchsorted(b_sorted, a - max_diff_s, side="left")
    hi = np.searchsorted(b_sorted, a + max_diff_s, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(a.size), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    jb_sorted = np.repeat(lo, counts) + offsets
    diffs = np.abs(a[ia] - b_sorted[jb_sorted])
    keep = diffs < max_diff_s
    ia, jb_sorted, diffs = ia[keep], jb_sorted[keep], diffs[keep]
    order = np.lexsort((jb_sorted, ia, diffs))
    used_a = np.zeros(a.size, dtype=bool)
    used_b = np.zeros(b.size, dtype=bool)
    out_a: list[int] = []
    out_b: list[int] = []
    for k in order:
        i = int(ia[k])
        j = int(order_b[jb_sorted[k]])
        if used_a[i] or used_b[j]:
            continue
        used_a[i] = used_b[j] = True
        out_a.append(i)
        out_b.append(j)
    idx_a = np.asarray(out_a, dtype=np.int64)
    idx_b = np.asarray(out_b, dtype=np.int64)
    s = np.argsort(a[idx_a], kind="stable")
    return idx_a[s], idx_b[s]
