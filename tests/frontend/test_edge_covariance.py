"""Covariance of a two-frame fit: neighbour pairs on the sample grid, correlation and split inflation."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.frontend.edge_covariance import (
    NOISE_ONLY_FACTOR,
    correlation_inflation,
    grid_neighbours,
    inverse_equilibrated,
    split_inflation,
    systematic_inflation,
)


def test_grid_neighbours_right_and_below_only() -> None:
    # Grid stride 4, border 4: columns 4, 8, 12; rows 4, 8. Sample (8, 4) is missing.
    us = np.array([4, 12, 4, 8, 12])
    vs = np.array([4, 4, 8, 8, 8])
    a, b = grid_neighbours(us, vs, 4)
    pairs = sorted(zip(a.tolist(), b.tolist(), strict=True))
    # right: (4,8)-(8,8), (8,8)-(12,8); below: (4,4)-(4,8), (12,4)-(12,8)
    assert pairs == sorted([(2, 3), (3, 4), (0, 2), (1, 4)])
    a, b = grid_neighbours(np.array([], dtype=int), np.array([], dtype=int), 4)
    assert a.size == b.size == 0


def _neighbours_by_search(us: np.ndarray, vs: np.ndarray, stride: int) -> tuple[list[int], list[int]]:
    """`grid_neighbours` written out: for each sample in order, the first sample of the cell to its right, then the
    same for the cell below."""
    cells = list(zip((us // stride).tolist(), (vs // stride).tolist(), strict=True))
    first = {}
    for k, c in enumerate(cells):
        first.setdefault(c, k)
    a, b = [], []
    for du, dv in ((1, 0), (0, 1)):
        for k, (cu, cv) in enumerate(cells):
            if (cu + du, cv + dv) in first:
                a.append(k)
                b.append(first[(cu + du, cv + dv)])
    return a, b


@pytest.mark.parametrize("seed", range(40))
def test_grid_neighbours_of_any_subset_order_and_shared_cells(seed: int) -> None:
    rng = np.random.default_rng(seed)
    st = int(rng.integers(1, 5))
    h, w = (int(x) for x in rng.integers(1, 25, 2))
    vs, us = np.mgrid[0 : h * st : st, 0 : w * st : st]
    us, vs = us.ravel() + int(rng.integers(0, st)), vs.ravel() + int(rng.integers(0, st))  # (off the grid's origin)
    keep = rng.random(us.size) < rng.uniform(0.2, 1.0)
    us, vs = us[keep], vs[keep]
    if seed % 2:  # any order
        p = rng.permutation(us.size)
        us, vs = us[p], vs[p]
    if seed % 4 == 3 and us.size:  # samples sharing a cell
        k = rng.integers(0, us.size, us.size // 3 + 1)
        us, vs = np.concatenate([us, us[k]]), np.concatenate([vs, vs[k]])
    a, b = grid_neighbours(us, vs, st)
    assert (a.tolist(), b.tolist()) == _neighbours_by_search(us, vs, st)


def _field(rho: float, h: int, w: int, seed: int) -> np.ndarray:
    """A separable AR(1) field with neighbour correlation ``rho`` in both directions, unit variance."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(h, w))
    s = np.sqrt(1 - rho**2)
    for i in range(1, h):
        z[i] = rho * z[i - 1] + s * z[i]
    for j in range(1, w):
        z[:, j] = rho * z[:, j - 1] + s * z[:, j]
    return z


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.8])
def test_correlation_inflation_of_an_ar1_field(rho: float) -> None:
    h, w = 120, 160
    vs, us = np.mgrid[0:h, 0:w]
    z = _field(rho, h, w, seed=4).ravel()
    nb = grid_neighbours(us.ravel(), vs.ravel(), 1)
    got = correlation_inflation(z, np.ones(z.size, bool), nb)
    # The neighbour correlation from ~38,000 pairs has a standard error below 0.01; 0.03 in rho leaves margin.
    lo, hi = max(rho - 0.03, 0.0), rho + 0.03
    assert ((1 + lo) / (1 - lo)) ** 2 <= got <= ((1 + hi) / (1 - hi)) ** 2
    assert correlation_inflation(z, np.zeros(z.size, bool), nb) == 1.0  # nothing valid: no correction


def test_correlation_inflation_is_bounded() -> None:
    z = np.arange(100.0)  # perfectly smooth
    nb = grid_neighbours(np.arange(100), np.zeros(100, int), 1)
    assert correlation_inflation(z / z.std(), np.ones(100, bool), nb) == pytest.approx(((1.98) / 0.02) ** 2)


def _spd(seed: int) -> np.ndarray:
    A = np.random.default_rng(seed).normal(size=(6, 6))
    return A @ A.T + 6 * np.eye(6)


def test_split_inflation_known_disagreement() -> None:
    H_p, H_d = _spd(1), _spd(2)
    x_p = np.array([1.0, 0, 0, 0, 0, 0]) * 1e-3
    x_d = np.array([0, 2.0, 0, 0, 0, 0]) * 1e-3
    for w in (1.0, 4.0):
        C = np.linalg.inv(H_p) + w * np.linalg.inv(H_d)
        d = x_p - x_d
        expected = max(float(d @ np.linalg.solve(C, d)) / 6, 1.0)
        assert split_inflation(H_p, H_p @ x_p, H_d, H_d @ x_d, w) == pytest.approx(expected, rel=1e-9)
    # Halves that agree more closely than their information says: no correction (never below 1).
    assert split_inflation(H_p, H_p @ x_p, H_d, H_d @ x_p, 1.0) == 1.0


def test_split_inflation_is_chi_square_under_the_model() -> None:
    """When the two halves' steps scatter as their information says, the factor averages to ~1 (before the floor)."""
    rng = np.random.default_rng(5)
    H_p, H_d = _spd(3), _spd(4)
    C = np.linalg.inv(H_p) + np.linalg.inv(H_d)
    L = np.linalg.cholesky(C)
    vals = []
    for _ in range(2000):
        d = L @ rng.normal(size=6)
        vals.append(split_inflation(H_p, H_p @ d, H_d, np.zeros(6), 1.0))
    # Floored at 1, E[max(chi2_6 / 6, 1)] = 1.224 (sampled with 2e6 draws); 2000 draws: standard error ~0.01.
    assert np.mean(vals) == pytest.approx(1.224, abs=0.05)
    # Scattering 3x beyond the model: the median factor is that of 9 chi2_6 / 6, 8.02 (standard error ~0.15).
    big = [split_inflation(H_p, H_p @ (3 * L @ rng.normal(size=6)), H_d, np.zeros(6), 1.0) for _ in range(2000)]
    assert np.median(big) == pytest.approx(8.02, abs=0.75)


def test_inverse_equilibrated() -> None:
    H = _spd(6) * np.array([1e6, 1e6, 1e6, 1, 1, 1])[:, None] * np.array([1e6, 1e6, 1e6, 1, 1, 1])[None, :]
    np.testing.assert_allclose(inverse_equilibrated(H) @ H, np.eye(6), atol=1e-8)


def test_systematic_inflation_from_noise_only_to_the_real_sensor_scale() -> None:
    """Halves that agree: the noise-only factor; large splits: the scale per unit of split (as before it)."""
    assert systematic_inflation(1.0, 24.0) == NOISE_ONLY_FACTOR
    assert systematic_inflation(0.5, 24.0) == NOISE_ONLY_FACTOR  # (below 1 is no split)
    assert systematic_inflation(2.0, 24.0) == pytest.approx(NOISE_ONLY_FACTOR + 24.0)
    # The median split of a real tuning sequence is 30-150: within 3 % of scale * split there.
    assert systematic_inflation(30.0, 24.0) == pytest.approx(24.0 * 30.0, rel=0.03)
    values = [systematic_inflation(s, 24.0) for s in np.linspace(1.0, 50.0, 20)]
    assert all(b > a for a, b in zip(values, values[1:], strict=False))
