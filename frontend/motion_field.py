"""The continuous motion field of the CeMNet paper, as batched, differentiable torch functions.

For a pixel at ``(x, y)`` relative to the principal point (pixels), with inverse depth ``rho = 1/Z``
(1/metres), the image velocity (pixels per frame) under a twist ``T = [tau, omega]`` is

    v(x) = rho(x) A(x) tau + B(x) omega = Q(x) T,

    A = [[fx, 0, -x],            B = [[-x*y/fy,        fx + x^2/fx, -fx*y/fy],
         [0, fy, -y]]                 [-fy - y^2/fy,   x*y/fx,       fy*x/fx]]

(the paper's ``A``, ``B`` with separate focal lengths). The twist is the motion of *scene points in the
camera frame*: a point moves as ``dX = tau + omega x X``, so to first order ``T_cur_prev = exp([tau, omega])``
(cemslam twist order ``[v, omega]``, see `cemslam.geometry.lie`) and the camera's own motion ``T_prev_cur`` is its
inverse. Stacking all pixels gives ``U = Q T`` with ``Q`` of shape (2N, 6); `motion_field` is ``MF(rho, T)``
and `fit_twist` is the weighted least-squares ``MF†(rho, U, w)``.

Every function works in float32 and float64 and keeps the autograd graph.
"""

from __future__ import annotations

import torch
from torch import Tensor

from cemslam.frontend.motion_field_np import motion_field_rows_np

__all__ = [
    "fit_twist", "fit_twist_with_covariance", "motion_field", "motion_field_matrix", "motion_field_rows_np",
    "normal_equations", "pixel_grid", "project_onto_motion_fields", "solve_normal_equations", "twist_covariance",
]


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _split_intrinsics(intrinsics: Tensor, like: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(B, 4) ``fx, fy, cx, cy`` -> four (B, 1) tensors with ``like``'s dtype and device."""
    _check(intrinsics.ndim == 2 and intrinsics.shape[-1] == 4, f"intrinsics must be (B, 4), got {tuple(intrinsics.shape)}")
    k = intrinsics.to(dtype=like.dtype, device=like.device)
    return k[:, 0:1], k[:, 1:2], k[:, 2:3], k[:, 3:4]


def pixel_grid(height: int, width: int, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Pixel coordinates relative to the principal point.

    Args:
        height, width: image size, pixels.
        intrinsics: (B, 4) ``fx, fy, cx, cy`` in pixels.

    Returns:
        ``(x, y)``: each (B, H*W), pixels, row-major order (pixel ``(u, v)`` at index ``v*W + u``).
    """
    _check(intrinsics.ndim == 2 and intrinsics.shape[-1] == 4, f"intrinsics must be (B, 4), got {tuple(intrinsics.shape)}")
    dtype = intrinsics.dtype if intrinsics.is_floating_point() else torch.float32
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=intrinsics.device),
        torch.arange(width, dtype=dtype, device=intrinsics.device),
        indexing="ij",
    )
    _, _, cx, cy = _split_intrinsics(intrinsics, u)
    return u.reshape(1, -1) - cx, v.reshape(1, -1) - cy


def motion_field_matrix(x: Tensor, y: Tensor, inv_depth: Tensor, intrinsics: Tensor) -> Tensor:
    """The per-point motion-field matrix ``Q(x) = [rho A(x), B(x)]``.

    Args:
        x, y: (B, N) pixel coordinates relative to the principal point, pixels.
        inv_depth: (B, N) inverse depth ``rho = 1/Z``, 1/metres.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.

    Returns:
        Q: (B, N, 2, 6); ``Q[b, i] @ [tau, omega]`` is the velocity of point i in pixels.
    """
    _check(x.ndim == 2 and x.shape == y.shape == inv_depth.shape,
           f"x, y, inv_depth must share a (B, N) shape, got {tuple(x.shape)}, {tuple(y.shape)}, {tuple(inv_depth.shape)}")
    fx, fy, _, _ = _split_intrinsics(intrinsics, x)
    rho = inv_depth
    zero = torch.zeros_like(x)
    row_x = torch.stack(
        [rho * fx, zero, -rho * x, -x * y / fy, fx + x * x / fx, -fx * y / fy], dim=-1
    )
    row_y = torch.stack(
        [zero, rho * fy, -rho * y, -fy - y * y / fy, x * y / fx, fy * x / fx], dim=-1
    )
    return torch.stack([row_x, row_y], dim=-2)


def _check_image_inputs(inv_depth: Tensor, intrinsics: Tensor) -> tuple[int, int, int]:
    _check(inv_depth.ndim == 4 and inv_depth.shape[1] == 1, f"inv_depth must be (B, 1, H, W), got {tuple(inv_depth.shape)}")
    _check(intrinsics.shape == (inv_depth.shape[0], 4),
           f"intrinsics must be (B, 4) with B={inv_depth.shape[0]}, got {tuple(intrinsics.shape)}")
    b, _, h, w = inv_depth.shape
    return b, h, w


def motion_field(inv_depth: Tensor, twist: Tensor, intrinsics: Tensor) -> Tensor:
    """``MF(rho, T)``: the flow that a twist induces.

    Args:
        inv_depth: (B, 1, H, W), 1/metres (0 where depth is unknown: such pixels get rotational flow only).
        twist: (B, 6) ``[tau (metres/frame), omega (radians/frame)]``, scene motion in the camera frame.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.

    Returns:
        flow: (B, 2, H, W), pixels, ``(u, v)`` displacement.
    """
    b, h, w = _check_image_inputs(inv_depth, intrinsics)
    _check(twist.shape == (b, 6), f"twist must be ({b}, 6), got {tuple(twist.shape)}")
    x, y = pixel_grid(h, w, intrinsics.to(inv_depth.dtype))
    x, y = x.expand(b, -1), y.expand(b, -1)
    Q = motion_field_matrix(x, y, inv_depth.reshape(b, -1), intrinsics)
    flow = torch.einsum("bnij,bj->bni", Q, twist.to(Q.dtype))
    return flow.permute(0, 2, 1).reshape(b, 2, h, w)


def normal_equations(Q: Tensor, residual: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """``H = sum_i w_i Q_i^T Q_i`` (B, 6, 6) and ``g = sum_i w_i Q_i^T r_i`` (B, 6).

    Args:
        Q: (B, N, 2, 6) from `motion_field_matrix`.
        residual: (B, N, 2), pixels.
        weights: (B, N), non-negative, one weight per point (both flow components).
    """
    _check(Q.ndim == 4 and Q.shape[-2:] == (2, 6), f"Q must be (B, N, 2, 6), got {tuple(Q.shape)}")
    _check(residual.shape == Q.shape[:-1], f"residual must be {tuple(Q.shape[:-1])}, got {tuple(residual.shape)}")
    _check(weights.shape == Q.shape[:2], f"weights must be {tuple(Q.shape[:2])}, got {tuple(weights.shape)}")
    b = Q.shape[0]
    Qf = Q.reshape(b, -1, 6)  # (B, 2N, 6): BLAS matmuls, much faster than einsum on the CPU
    Qw = Qf * weights.repeat_interleave(2, dim=1)[..., None]
    Qw_t = Qw.transpose(1, 2)
    H = Qw_t @ Qf
    g = (Qw_t @ residual.reshape(b, -1, 1))[..., 0]
    return H, g


def solve_normal_equations(H: Tensor, g: Tensor) -> Tensor:
    """Solve ``H T = g`` (B, 6, 6), (B, 6) with Jacobi equilibration (keeps float32 accurate).

    The columns of ``Q`` differ in scale (``rho f`` versus ``f + x^2/f``), so the system is scaled by
    ``D = diag(H)^-1/2`` before the solve: ``(D H D) y = D g``, ``T = D y``.
    """
    d = torch.rsqrt(torch.clamp(torch.diagonal(H, dim1=-2, dim2=-1), min=torch.finfo(H.dtype).tiny))
    Hs = H * d[:, :, None] * d[:, None, :]
    return d * torch.linalg.solve(Hs, d * g)


def fit_twist(inv_depth: Tensor, flow: Tensor, weights: Tensor, intrinsics: Tensor) -> Tensor:
    """``MF†(rho, U, w)``: weighted least-squares twist of a flow field.

    Solves ``argmin_T sum_i w_i ||v_i - Q_i T||^2``. Differentiable in ``flow``, ``weights`` and
    ``inv_depth``.

    Args:
        inv_depth: (B, 1, H, W), 1/metres.
        flow: (B, 2, H, W), pixels.
        weights: (B, 1, H, W), non-negative (0 drops a pixel, e.g. where depth is invalid).
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.

    Returns:
        twist: (B, 6) ``[tau, omega]`` (see module docstring for the sign convention).
    """
    _, _, _, H, g = _weighted_system(inv_depth, flow, weights, intrinsics)
    return solve_normal_equations(H, g)


def _weighted_system(
    inv_depth: Tensor, flow: Tensor, weights: Tensor, intrinsics: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Check the inputs of `fit_twist` and build its weighted least-squares system.

    Returns:
        ``(Q (B, N, 2, 6), U (B, N, 2) pixels, w (B, N), H (B, 6, 6), g (B, 6))`` with ``N = H * W``.
    """
    b, h, w = _check_image_inputs(inv_depth, intrinsics)
    _check(flow.shape == (b, 2, h, w), f"flow must be ({b}, 2, {h}, {w}), got {tuple(flow.shape)}")
    _check(weights.shape == (b, 1, h, w), f"weights must be ({b}, 1, {h}, {w}), got {tuple(weights.shape)}")
    x, y = pixel_grid(h, w, intrinsics.to(inv_depth.dtype))
    Q = motion_field_matrix(x.expand(b, -1), y.expand(b, -1), inv_depth.reshape(b, -1), intrinsics)
    U = flow.reshape(b, 2, -1).permute(0, 2, 1)
    wf = weights.reshape(b, -1)
    H, g = normal_equations(Q, U, wf)
    return Q, U, wf, H, g


def project_onto_motion_fields(
    inv_depth: Tensor, flow: Tensor, weights: Tensor, intrinsics: Tensor
) -> tuple[Tensor, Tensor]:
    """``MF(rho, MF†(rho, U, w))``: the closest ego-motion flow to ``flow`` (used by ``L_OP``).

    Returns:
        ``(projected_flow (B, 2, H, W) pixels, twist (B, 6))``.
    """
    twist = fit_twist(inv_depth, flow, weights, intrinsics)
    return motion_field(inv_depth, twist, intrinsics), twist


def twist_covariance(H: Tensor, weighted_sq_residual_sum: Tensor, weight_sum: Tensor) -> Tensor:
    """Covariance ``sigma^2 (Q^T W Q)^-1`` of a WLS twist, with ``sigma^2`` from the weighted residuals.

    ``sigma^2 = sum_i w_i ||r_i||^2 / (2 sum_i w_i - 6)`` (two residual components per point, six unknowns).

    Args:
        H: (B, 6, 6) ``Q^T W Q`` from `normal_equations`.
        weighted_sq_residual_sum: (B,) ``sum_i w_i ||r_i||^2``, pixels^2.
        weight_sum: (B,) ``sum_i w_i``.

    Returns:
        (B, 6, 6) covariance in ``[tau, omega]`` order (metres, radians).
    """
    _check(H.ndim == 3 and H.shape[-2:] == (6, 6), f"H must be (B, 6, 6), got {tuple(H.shape)}")
    dof = torch.clamp(2.0 * weight_sum - 6.0, min=1.0)
    sigma2 = weighted_sq_residual_sum / dof
    return sigma2[:, None, None] * torch.linalg.inv(H)


def fit_twist_with_covariance(
    inv_depth: Tensor, flow: Tensor, weights: Tensor, intrinsics: Tensor
) -> tuple[Tensor, Tensor]:
    """`fit_twist` plus its covariance (`twist_covariance`).

    Returns:
        ``(twist (B, 6), covariance (B, 6, 6))``, both in ``[tau, omega]`` order.
    """
    Q, U, wf, H, g = _weighted_system(inv_depth, flow, weights, intrinsics)
    twist = solve_normal_equations(H, g)
    r = U - torch.einsum("bnij,bj->bni", Q, twist)
    cov = twist_covariance(H, (wf * (r * r).sum(-1)).sum(-1), wf.sum(-1))
    return twist, cov
