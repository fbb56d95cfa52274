"""Batched, differentiable SE(3)/SO(3) maps in torch (the torch twin of `cemslam.geometry.lie`).

Conventions follow `cemslam.geometry.lie`: twists are ordered ``[v, omega]`` (metres, radians) and transforms are
4x4 homogeneous matrices. Every function works in float32 and float64, on any device, and keeps the
autograd graph; the exponential map has no NaN gradient at ``omega = 0``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["hat", "so3_exp", "se3_exp", "se3_inv", "so3_angle"]


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _small_angle_threshold(dtype: torch.dtype) -> float:
    """Angle (radians) below which the Taylor series replaces the closed forms.

    The closed form of ``(theta - sin theta) / theta^3`` loses about ``eps / theta^2`` relative accuracy,
    the series truncated after ``theta^6`` errs by about ``theta^8 / 10!``; these thresholds keep both
    near the dtype's resolution.
    """
    return 2e-2 if dtype == torch.float64 else 2e-1


def hat(w: Tensor) -> Tensor:
    """Skew-symmetric matrices of 3-vectors.

    Args:
        w: (B, 3).

    Returns:
        (B, 3, 3) with ``hat(w) @ x == cross(w, x)``.
    """
    _check(w.ndim == 2 and w.shape[-1] == 3, f"w must be (B, 3), got {tuple(w.shape)}")
    zero = torch.zeros_like(w[:, 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -wz, wy], dim=-1),
            torch.stack([wz, zero, -wx], dim=-1),
            torch.stack([-wy, wx, zero], dim=-1),
        ],
        dim=-2,
    )


def _rodrigues_coefficients(w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``a = sin t / t``, ``b = (1 - cos t) / t^2``, ``c = (t - sin t) / t^3`` for ``t = |w|``, each (B, 1, 1).

    The small-angle branch evaluates the Taylor series in ``t^2`` and the large-angle branch sees a
    "safe" angle, so neither branch produces NaN values or gradients (the ``torch.where`` trick).
    """
    theta2 = (w * w).sum(-1)
    small = theta2 < _small_angle_threshold(w.dtype) ** 2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(safe2)
    s, co = torch.sin(t), torch.cos(t)
    a_big = s / t
    b_big = (1.0 - co) / safe2
    c_big = (t - s) / (safe2 * t)
    t2 = torch.where(small, theta2, torch.zeros_like(theta2))
    t4 = t2 * t2
    t6 = t4 * t2
    a_small = 1.0 - t2 / 6.0 + t4 / 120.0 - t6 / 5040.0
    b_small = 0.5 - t2 / 24.0 + t4 / 720.0 - t6 / 40320.0
    c_small = 1.0 / 6.0 - t2 / 120.0 + t4 / 5040.0 - t6 / 362880.0
    a = torch.where(small, a_small, a_big)
    b = torch.where(small, b_small, b_big)
    c = torch.where(small, c_small, c_big)
    return a[:, None, None], b[:, None, None], c[:, None, None]


def so3_exp(w: Tensor) -> Tensor:
    """Rotation matrices ``exp(hat(w))`` (Rodrigues).

    Args:
        w: (B, 3) axis-angle vectors, radians.

    Returns:
        (B, 3, 3) rotation matrices, same dtype and device as ``w``.
    """
    _check(w.ndim == 2 and w.shape[-1] == 3, f"w must be (B, 3), got {tuple(w.shape)}")
    _check(w.is_floating_point(), f"w must be floating point, got {w.dtype}")
    K = hat(w)
    a, b, _ = _rodrigues_coefficients(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def se3_exp(xi: Tensor) -> Tensor:
    """4x4 transforms ``exp(xi)`` of twists ``xi = [v, omega]``.

    ``R = exp(hat(omega))`` and ``t = J_l(omega) v`` with the left Jacobian
    ``J_l = I + b hat(omega) + c hat(omega)^2``, exactly as `cemslam.geometry.lie.se3_exp`.

    Args:
        xi: (B, 6) twists ``[v (metres), omega (radians)]``.

    Returns:
        (B, 4, 4) rigid transforms, same dtype and device as ``xi``.

    Raises:
        ValueError: if ``xi`` is not a floating-point (B, 6) tensor.
    """
    _check(xi.ndim == 2 and xi.shape[-1] == 6, f"xi must be (B, 6), got {tuple(xi.shape)}")
    _check(xi.is_floating_point(), f"xi must be floating point, got {xi.dtype}")
    v, w = xi[:, :3], xi[:, 3:]
    K = hat(w)
    K2 = K @ K
    a, b, c = _rodrigues_coefficients(w)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(K)
    R = eye + a * K + b * K2
    J = eye + b * K + c * K2
    t = (J @ v[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], dim=-1)  # (B, 3, 4)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def se3_inv(T: Tensor) -> Tensor:
    """Inverse of rigid transforms (uses ``R^T``, not a general matrix inverse).

    Args:
        T: (B, 4, 4) rigid transforms.

    Returns:
        (B, 4, 4) ``T^-1`` with rotation ``R^T`` and translation ``-R^T t``.
    """
    _check(T.ndim == 3 and T.shape[-2:] == (4, 4), f"T must be (B, 4, 4), got {tuple(T.shape)}")
    Rt = T[:, :3, :3].transpose(-1, -2)
    t = -(Rt @ T[:, :3, 3:4])
    top = torch.cat([Rt, t], dim=-1)
    return torch.cat([top, T[:, 3:4, :]], dim=-2)


def so3_angle(R: Tensor, eps: float | None = None) -> Tensor:
    """Rotation angle of rotation matrices, ``arccos(clamp((tr R - 1) / 2, -1 + eps, 1 - eps))``.

    The clamp margin keeps the gradient finite (``d arccos(x)/dx`` is infinite at ``|x| = 1``); the price
    is a floor of ``arccos(1 - eps) ~ sqrt(2 eps)`` on the returned angle near identity (about 1.4e-6 rad
    in float64, 1.4e-3 rad in float32 with the default ``eps``), where the gradient is exactly zero.

    Args:
        R: (B, 3, 3) rotation matrices (a 4x4 transform's top-left block works too).
        eps: clamp margin; default 1e-12 for float64 and 1e-6 otherwise.

    Returns:
        (B,) angles, radians, in ``[0, pi]``.
    """
    _check(R.ndim == 3 and R.shape[-2:] == (3, 3), f"R must be (B, 3, 3), got {tuple(R.shape)}")
    if eps is None:
        eps = 1e-12 if R.dtype == torch.float64 else 1e-6
    tr = torch.diagonal(R, dim1=-2, dim2=-1).sum(-1)
    return torch.arccos(torch.clamp((tr - 1.0) / 2.0, -1.0 + eps, 1.0 - eps))
