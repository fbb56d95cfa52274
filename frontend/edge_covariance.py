"""How certain a two-frame motion estimate is: its (6, 6) covariance from the least-squares fit that made it.

The information ``J^T W J`` of a least-squares fit is the inverse covariance only when the residuals are
independent and the model holds. On real images neither is true: neighbouring pixels' errors are correlated,
and systematic errors (colour/depth misregistration, rolling shutter, blur, depth bias) move the estimate by far
more than the residual noise suggests. Two factors measured on each fit correct for that:

* `correlation_inflation`: the correlation of neighbouring samples' residuals, as fewer independent samples;
* `split_inflation`: how much the photometric and the depth halves of the data disagree beyond their information.

Measured effect (normalised squared errors against ground truth): docs/tuning/covariance.md.
All twists and covariances are ``[v, omega]`` (metres, radians).
"""

from __future__ import annotations

import numpy as np


def solve_equilibrated(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve ``H x = g`` ((6, 6), (6,)) with Jacobi equilibration (the columns of ``Q`` differ in scale)."""
    d = 1.0 / np.sqrt(np.maximum(np.diag(H), 1e-300))
    return d * np.linalg.solve(H * d[:, None] * d[None, :], d * g)


def grid_neighbours(us: np.ndarray, vs: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of sample points that are neighbours on the ``stride`` pixel grid (right or below).

    Args:
        us, vs: (N,) int pixel coordinates of the samples (on a grid of spacing ``stride``).

    Returns:
        ``(a, b)``: (M,) int indices into the samples, ``b`` the right or lower neighbour of ``a``: first every
        right pair, then every lower one, each in the order of ``a``. Where several samples share a grid cell, the
        first of them stands for it.
    """
    gu, gv = us // stride, vs // stride
    w = int(gu.max()) + 2 if gu.size else 1
    key = gv.astype(np.int64) * w + gu
    if key.size:
        # One lookup table over the grid: (cell -> sample) in O(N), where every cell holds one sample at most.
        key = key - int(key.min())
        cell = np.full(int(key.max()) + w + 1, -1, np.int64)
        cell[key] = np.arange(key.size)
        if np.count_nonzero(cell >= 0) == key.size:
            a_all, b_all = [], []
            for step in (1, w):
                nb = cell[key + step]
                hit = nb >= 0
                a_all.append(np.nonzero(hit)[0])
                b_all.append(nb[hit])
            return np.concatenate(a_all), np.concatenate(b_all)
    # Shared cells (or none): search the sorted keys, the first sample of a cell first.
    order = np.argsort(key, kind="stable")
    sk = key[order]
    a_all, b_all = [], []
    for step in (1, w):
        pos = np.searchsorted(sk, key + step)
        pos_c = np.minimum(pos, len(sk) - 1)
        hit = (pos < len(sk)) & (sk[pos_c] == key + step)
        a_all.append(np.nonzero(hit)[0])
        b_all.append(order[pos_c[hit]])
    return np.concatenate(a_all), np.concatenate(b_all)


def split_inflation(H_p: np.ndarray, g_p: np.ndarray, H_d: np.ndarray, g_d: np.ndarray, depth_weight: float) -> float:
    """How much more the photometric and the depth halves of the data disagree than their information allows.

    Each half alone gives a Gauss-Newton step, ``H_p^-1 g_p`` and ``H_d^-1 g_d``; under the least-squares noise
    model their difference ``d`` has covariance ``H_p^-1 + depth_weight H_d^-1`` (the depth term's information is
    weighted by ``depth_weight``), so ``d^T (...)^-1 d / 6`` is near 1 when the model holds and is the factor by
    which both are too confident when it does not (at least 1).

    Args:
        H_p, H_d: (6, 6) information of the photometric and (weighted) depth terms, ``[v, omega]``;
        g_p, g_d: (6,) their gradients (``-J^T W r``).
    """
    try:
        d = solve_equilibrated(H_p, g_p) - solve_equilibrated(H_d, g_d)
        C = inverse_equilibrated(H_p) + depth_weight * inverse_equilibrated(H_d)
        kappa = float(d @ np.linalg.solve(C, d)) / 6.0
    except np.linalg.LinAlgError:
        return 1.0
    return max(kappa, 1.0) if np.isfinite(kappa) else 1.0


def inverse_equilibrated(H: np.ndarray) -> np.ndarray:
    """``H^-1`` of a (6, 6) normal matrix, computed on its unit-diagonal scaling."""
    dsc = 1.0 / np.sqrt(np.maximum(np.diag(H), 1e-300))
    return dsc[:, None] * np.linalg.inv(H * dsc[:, None] * dsc[None, :]) * dsc[None, :]


NOISE_ONLY_FACTOR = 3.0
"""What the corrected information misses when the two halves of the data agree (split factor 1): the residuals'
noise model alone (robust weights, interpolation). Measured on noisy synthetic sequences, whose only error is
white depth noise: docs/tuning/covariance.md."""


def systematic_inflation(split: float, scale: float) -> float:
    """Factor on the correlation-corrected covariance of a photometric + depth refinement.

    ``NOISE_ONLY_FACTOR`` where the halves agree, plus ``scale`` per unit of `split_inflation` beyond 1: the
    systematic error the split sees is a part of all there is (what is shared by both halves, it cannot see), and
    ``scale`` is the whole over that part. For the large splits of real sensors this is ``scale * split``.

    Args:
        split: `split_inflation` (>= 1); scale: ``frontend.measured_cov_scale``.
    """
    return NOISE_ONLY_FACTOR + scale * (max(split, 1.0) - 1.0)


MAX_NEIGHBOUR_CORRELATION = 0.98
"""Upper bound of the neighbour correlation in `correlation_inflation` (an inflation of at most ~10^4)."""


def correlation_inflation(z: np.ndarray, valid: np.ndarray, neighbours: tuple[np.ndarray, np.ndarray]) -> float:
    """Variance inflation of a least-squares estimate from residuals correlated between neighbouring samples.

    With ``rho`` the correlation of the whitened residuals of neighbouring grid samples, an AR(1) field in both
    image directions holds ``N_eff = N ((1 - rho) / (1 + rho))^2`` independent samples, so the information
    ``J^T W J`` of ``N`` samples is ``((1 + rho) / (1 - rho))^2`` times too large.

    Args:
        z: (N,) whitened residuals (residual / robust scale); valid: (N,) bool, the samples that count;
        neighbours: index pairs from `grid_neighbours`.
    """
    a, b = neighbours
    keep = valid[a] & valid[b]
    if int(np.count_nonzero(keep)) < 20:
        return 1.0
    za, zb = np.clip(z[a[keep]], -3.0, 3.0), np.clip(z[b[keep]], -3.0, 3.0)
    za, zb = za - za.mean(), zb - zb.mean()
    denom = float(np.sqrt(np.dot(za, za) * np.dot(zb, zb)))
    rho = float(np.dot(za, zb)) / denom if denom > 0 else 0.0
    rho = min(max(rho, 0.0), MAX_NEIGHBOUR_CORRELATION)
    return ((1.0 + rho) / (1.0 - rho)) ** 2


def twist_covariance(H: np.ndarray, weighted_sq_residual_sum: float, weight_sum: float) -> np.ndarray:
    """`cemslam.frontend.motion_field.twist_covariance` of one WLS system: (6, 6) ``H`` -> (6, 6) covariance.

    Torch is imported here, not with the module: this is the classical front end's only torch call, reached only
    when the photometric refinement is off or skipped. (NumPy's inverse differs from torch's in the last bits.)
    """
    import torch

    from cemslam.frontend import motion_field as mf

    return mf.twist_covariance(
        torch.from_numpy(H[None]), torch.tensor([weighted_sq_residual_sum]),
        torch.tensor([weight_sum], dtype=torch.float64),
    )[0].numpy()
