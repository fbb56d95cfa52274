"""Differentiable image warping for the CeMNet photometric losses.

* `backward_warp` is the paper's ``W(I_{t+delta}, U)``: it samples an image at ``x + U(x)`` with bilinear
  interpolation (spatial-transformer style), so ``W(I_1, U) ~ I_0`` when ``U`` is the flow from frame 0 to
  frame 1.
* `rigid_flow` is the exact (not first-order) pixel displacement that a rigid motion ``T_cur_ref`` induces
  for a reference depth map; it drives Net_POSE's self-supervised 3D-warp loss. For small motions it agrees
  with `cemslam.frontend.motion_field.motion_field` of the twist ``log(T_cur_ref)`` to first order.

Pixel ``(u, v)`` is column ``u``, row ``v``; flows are ``(du, dv)`` in pixels, channel 0 = ``du``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["backward_warp", "rigid_flow", "pixel_coordinates"]


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def pixel_coordinates(height: int, width: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Absolute pixel coordinates ``(u, v)``, each (1, 1, H, W), pixels (column, row)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return u[None, None], v[None, None]


def backward_warp(image: Tensor, flow: Tensor) -> tuple[Tensor, Tensor]:
    """Sample ``image`` at ``x + flow(x)`` (bilinear, differentiable in both arguments).

    Pixel coordinates map to ``grid_sample``'s normalised coordinates with ``align_corners=True``:
    ``u_n = 2 u / (W - 1) - 1``, ``v_n = 2 v / (H - 1) - 1``, so pixel centres ``0`` and ``W - 1`` are
    the extreme samples. Samples outside the image use border padding, and are flagged by ``in_view``.

    Args:
        image: (B, C, H, W) image to sample (e.g. ``I_{t+delta}``), any units; H, W >= 2.
        flow: (B, 2, H, W) displacement ``(du, dv)`` in pixels from each output pixel to its sample point.

    Returns:
        ``(warped, in_view)``: warped (B, C, H, W) in the image's units, in the promoted dtype of
        ``image`` and ``flow``; in_view (B, 1, H, W) float 0/1 (no gradient), 1 where the sample point lies
        inside the image, ``0 <= u + du <= W - 1`` and ``0 <= v + dv <= H - 1``.

    Raises:
        ValueError: on shapes that do not match, non-float inputs, or an image smaller than 2x2.
    """
    _check(image.ndim == 4, f"image must be (B, C, H, W), got {tuple(image.shape)}")
    b, _, h, w = image.shape
    _check(flow.shape == (b, 2, h, w), f"flow must be ({b}, 2, {h}, {w}), got {tuple(flow.shape)}")
    _check(h >= 2 and w >= 2, f"image must be at least 2x2 pixels, got {h}x{w}")
    _check(image.is_floating_point() and flow.is_floating_point(), "image and flow must be floating point")
    dtype = torch.promote_types(image.dtype, flow.dtype)
    image, flow = image.to(dtype), flow.to(dtype)
    u, v = pixel_coordinates(h, w, dtype, image.device)
    su = u + flow[:, 0:1]
    sv = v + flow[:, 1:2]
    grid = torch.stack([2.0 * su / (w - 1) - 1.0, 2.0 * sv / (h - 1) - 1.0], dim=-1)[:, 0]  # (B, H, W, 2)
    warped = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)
    with torch.no_grad():
        in_view = ((su >= 0) & (su <= w - 1) & (sv >= 0) & (sv <= h - 1)).to(dtype)
    return warped, in_view


def rigid_flow(
    depth_m: Tensor, T_cur_ref: Tensor, intrinsics: Tensor, min_depth: float = 1e-6
) -> tuple[Tensor, Tensor]:
    """Exact flow of a rigid motion: reference pixels projected into the current frame.

    Each reference pixel ``(u, v)`` with depth ``Z`` back-projects to ``X_ref``; ``X_cur = T_cur_ref X_ref``
    projects to ``(u', v')``; the flow is ``(u' - u, v' - v)``. Pinhole model without distortion.

    Args:
        depth_m: (B, 1, H, W) reference depth, metres (0 or non-finite = unknown).
        T_cur_ref: (B, 4, 4) rigid transform from the reference to the current camera frame
            (``X_cur = T_cur_ref @ X_ref``); for a twist ``[tau, omega]`` of `motion_field`,
            ``T_cur_ref ~ se3_exp([tau, omega])``.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.
        min_depth: transformed points with ``Z_cur <= min_depth`` metres count as behind the camera.

    Returns:
        ``(flow, valid)``: flow (B, 2, H, W) pixels, 0 where invalid; valid (B, 1, H, W) float 0/1 (no
        gradient), 1 where the reference depth is positive and finite and the point stays in front of the
        current camera. Gradients are finite everywhere.

    Raises:
        ValueError: on shapes that do not match.
    """
    _check(depth_m.ndim == 4 and depth_m.shape[1] == 1, f"depth_m must be (B, 1, H, W), got {tuple(depth_m.shape)}")
    b, _, h, w = depth_m.shape
    _check(T_cur_ref.shape == (b, 4, 4), f"T_cur_ref must be ({b}, 4, 4), got {tuple(T_cur_ref.shape)}")
    _check(intrinsics.shape == (b, 4), f"intrinsics must be ({b}, 4), got {tuple(intrinsics.shape)}")
    _check(depth_m.is_floating_point(), f"depth_m must be floating point, got {depth_m.dtype}")
    dtype = torch.promote_types(depth_m.dtype, T_cur_ref.dtype)
    depth = depth_m.to(dtype)
    T = T_cur_ref.to(dtype)
    k = intrinsics.to(dtype=dtype, device=depth.device)
    fx, fy, cx, cy = (k[:, i].view(b, 1, 1, 1) for i in range(4))
    u, v = pixel_coordinates(h, w, dtype, depth.device)

    depth_ok = torch.isfinite(depth) & (depth > 0)
    z = torch.where(depth_ok, depth, torch.zeros_like(depth))
    X = torch.cat([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=1).reshape(b, 3, -1)  # (B, 3, HW)
    Xc = (T[:, :3, :3] @ X + T[:, :3, 3:4]).reshape(b, 3, h, w)
    zc = Xc[:, 2:3]
    valid = depth_ok & (zc > min_depth)
    zc_safe = torch.where(valid, zc, torch.ones_like(zc))
    du = fx * Xc[:, 0:1] / zc_safe + cx - u
    dv = fy * Xc[:, 1:2] / zc_safe + cy - v
    flow = torch.where(valid, torch.cat([du, dv], dim=1), torch.zeros_like(Xc[:, :2]))
    return flow, valid.to(dtype).detach()
