"""The working resolution: full-resolution frames shrunk by an integer factor (the front end tracks at it; input
reading and its checks shrink frames the same way, so these functions sit below both).

Images wider than ``max_width`` are shrunk by ``f = round(W / max_width)``: RGB and grey by area averaging
(`shrink`), depth by averaging the valid depths of each ``f x f`` block (`downsample_depth`), and the
intrinsics to match (`working_resolution`).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["downsample_depth", "shrink", "working_factor", "working_resolution"]


def downsample_depth(depth_m: np.ndarray, factor: int, max_spread_m: float = 0.1) -> np.ndarray:
    """Block-average valid depths over ``factor x factor`` blocks; blocks straddling an edge become invalid.

    Args:
        depth_m: (H, W) metres, 0 = invalid.
        factor: integer block size.
        max_spread_m: blocks whose valid depths span more than this are set to 0.

    Returns:
        (H // factor, W // factor) float32 metres.
    """
    h, w = depth_m.shape[0] // factor, depth_m.shape[1] // factor
    d = np.asarray(depth_m[: h * factor, : w * factor], dtype=np.float32)
    # The factor^2 strided sub-images as contiguous planes (one copy): the element-wise passes over them are several
    # times faster than over strided views, and much faster than reductions over small axes.
    planes = np.ascontiguousarray(d.reshape(h, factor, w, factor).transpose(1, 3, 0, 2)).reshape(factor * factor, h, w)
    valid = planes > 0
    total = np.zeros((h, w), np.float32)
    lo = np.full((h, w), np.float32(1e6))
    for q, v in zip(planes, valid, strict=True):  # (the sum in the sub-images' row-major order)
        total += q
        np.minimum(lo, q, out=lo, where=v)
    count = valid.sum(axis=0, dtype=np.float32)
    hi = np.maximum(planes.max(axis=0), np.float32(0.0))
    bad = (count <= 0.5 * factor * factor) | (hi - lo > max_spread_m)
    np.divide(total, np.maximum(count, 1.0, out=count), out=total)
    total[bad] = 0.0
    return total


def working_factor(width: int, max_width: int) -> int:
    """Integer shrink factor from a ``width``-pixel image to the working resolution (see `working_resolution`);
    the working image is ``width // factor`` pixels wide."""
    return max(1, round(width / max_width))


def working_resolution(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, max_width: int
                       ) -> tuple[np.ndarray, np.ndarray, int]:
    """Check a full-resolution frame and bring its depth and intrinsics to the working resolution.

    Images wider than ``max_width`` are shrunk by the integer factor ``f = round(W / max_width)``.

    Args:
        rgb: (H, W, 3) uint8 RGB, or (h, w, 3) when it was decoded at the working size already.
        depth_m: (H, W) float32 metres, 0 = invalid.
        intrinsics: (4,) ``fx, fy, cx, cy`` of the full-resolution image, pixels.

    Returns:
        ``(depth (h, w) float32 metres, intrinsics (4,) at that size, f)``; shrink images with `shrink`.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth_m.ndim != 2:
        raise ValueError(f"depth_m must be (H, W), got {depth_m.shape}")
    H, W = depth_m.shape
    f = working_factor(W, max_width)
    if rgb.shape[:2] != (H, W) and not (f > 1 and rgb.shape[:2] == (H // f, W // f)):
        raise ValueError(f"rgb must be {depth_m.shape} like depth_m, or already shrunk to {(H // f, W // f)} (the "
                         f"working size), got {rgb.shape[:2]}")
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
    if K.shape != (4,):
        raise ValueError(f"intrinsics must be (4,) fx, fy, cx, cy, got {K.shape}")
    depth = downsample_depth(depth_m, f) if f > 1 else depth_m.astype(np.float32, copy=False)
    h, w = depth.shape
    sx, sy = w / W, h / H
    Ks = np.array([K[0] * sx, K[1] * sy, (K[2] + 0.5) * sx - 0.5, (K[3] + 0.5) * sy - 0.5])
    return depth, Ks, f


def shrink(img: np.ndarray, factor: int, shape: tuple[int, ...]) -> np.ndarray:
    """``img`` (H, W[, C]) area-averaged by ``factor`` to ``shape[:2]`` = (h, w) (unchanged when ``factor`` is 1 or
    ``img`` has that size already)."""
    if factor == 1 or img.shape[:2] == tuple(shape[:2]):
        return img
    h, w = shape[:2]
    return cv2.resize(img[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA)
