"""The motion-field rows of `cemslam.frontend.motion_field` in NumPy, for the classical front end (no torch).

See `cemslam.frontend.motion_field` for the model: ``v(x) = rho(x) A(x) tau + B(x) omega = Q(x) T``.
"""

from __future__ import annotations

import numpy as np


def motion_field_rows_np(x: np.ndarray, y: np.ndarray, inv_depth: np.ndarray, fx: float, fy: float,
                         out: np.ndarray | None = None) -> np.ndarray:
    """`cemslam.frontend.motion_field.motion_field_matrix` for many points in NumPy, points last.

    ``Qt[k, :, i]`` is row k of ``Q`` at point i.

    The layout makes the chain rule of any per-pixel residual cheap: for a residual with image gradient
    ``(gu, gv)`` (N,), its (6, N) Jacobian with respect to the twist is ``Qt[0] * gu + Qt[1] * gv``.

    Args:
        x, y: (N,) pixel coordinates relative to the principal point, pixels.
        inv_depth: (N,) ``rho = 1/Z``, 1/metres.
        fx, fy: focal lengths, pixels.
        out: optional (2, 6, N) float64 array to write the result into (an iterative solver reuses one).

    Returns:
        (2, 6, N) float64, twist order ``[tau, omega]`` (``out`` when given).
    """
    if not (x.shape == y.shape == inv_depth.shape and x.ndim == 1):
        raise ValueError(f"x, y, inv_depth must share an (N,) shape, got {x.shape}, {y.shape}, {inv_depth.shape}")
    if out is None:
        Qt = np.zeros((2, 6, x.size))
    elif out.shape != (2, 6, x.size) or out.dtype != np.float64:
        raise ValueError(f"out must be (2, 6, {x.size}) float64, got {out.shape} {out.dtype}")
    else:
        Qt = out
        Qt[0, 1] = 0.0
        Qt[1, 0] = 0.0
    rho = inv_depth
    xy = x * y
    np.multiply(rho, fx, out=Qt[0, 0])
    np.multiply(rho, -x, out=Qt[0, 2])
    np.multiply(xy, -1.0 / fy, out=Qt[0, 3])
    np.multiply(x, x, out=Qt[0, 4])  # fx + x^2 / fx
    Qt[0, 4] *= 1.0 / fx
    Qt[0, 4] += fx
    np.multiply(y, -fx / fy, out=Qt[0, 5])
    np.multiply(rho, fy, out=Qt[1, 1])
    np.multiply(rho, -y, out=Qt[1, 2])
    np.multiply(y, y, out=Qt[1, 3])  # -fy - y^2 / fy
    Qt[1, 3] *= 1.0 / fy
    np.subtract(-fy, Qt[1, 3], out=Qt[1, 3])
    np.multiply(xy, 1.0 / fx, out=Qt[1, 4])
    np.multiply(x, fy / fx, out=Qt[1, 5])
    return Qt
