"""Bringing a frame to the working resolution of the flow front ends: a `PreparedFrame`.

`prepare_frame` shrinks a full-resolution frame (`cemslam.geometry.resolution.working_resolution`), and
`prepare_working_frame` makes the record from images already at that size: the grey image as float32, its
gradient, the depth gradient with its validity, and the interleaved arrays the refinement samples.
"""

from __future__ import annotations

import cv2
import numpy as np

from cemslam.frontend.frames import PreparedFrame
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.geometry.resolution import downsample_depth, shrink, working_resolution

__all__ = ["prepare_frame", "prepare_working_frame", "sobel"]


def sobel(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) float32 -> ``(d/du, d/dv)``, each (h, w) float32: the smoothed central-difference (Sobel) gradient."""
    return cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)


def prepare_frame(config: OdometryConfig, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray,
                  index: int = -1, timestamp_s: float = 0.0, depth_timestamp_s: float | None = None) -> PreparedFrame:
    """Convert a full-resolution frame to the working resolution of ``config.max_width`` (`working_resolution`,
    `shrink`).

    ``rgb`` is (H, W, 3) uint8 RGB, or (h, w, 3) already at the working size (decoded smaller), ``depth_m``
    (H, W) float32 metres (0 = invalid) and ``intrinsics`` (4,) ``fx, fy, cx, cy`` of the full-resolution
    image, pixels; ``timestamp_s`` the colour and ``depth_timestamp_s`` the depth capture time, seconds (None:
    captured with the colour).
    """
    depth, Ks, f = working_resolution(rgb, depth_m, intrinsics, config.max_width)
    gray = shrink(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), f, depth.shape)  # (as they are when already that size)
    rgb_small = shrink(rgb, f, depth.shape)
    return prepare_working_frame(gray, depth, Ks, index, timestamp_s, rgb_small, depth_timestamp_s)


def prepare_working_frame(gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                          timestamp_s: float = 0.0, rgb: np.ndarray | None = None,
                          depth_timestamp_s: float | None = None) -> PreparedFrame:
    """A `PreparedFrame` from images already at working resolution (e.g. a stored keyframe).

    Args:
        gray: (h, w) uint8; depth_m: (h, w) float32 metres (0 = invalid); intrinsics: (4,) ``fx, fy, cx, cy`` at that
            size, pixels; rgb: (h, w, 3) uint8 or None; timestamps as for `prepare_frame`.

    Depth gradients count as valid only where the whole 3x3 neighbourhood has depth and is smooth.
    """
    if gray.ndim != 2 or gray.dtype != np.uint8 or depth_m.shape != gray.shape:
        raise ValueError(f"need (h, w) uint8 gray and depth of the same size, got {gray.shape} {gray.dtype}, "
                         f"{depth_m.shape}")
    depth = depth_m.astype(np.float32, copy=False)
    gray_f32 = gray.astype(np.float32)
    gu, gv = sobel(gray_f32)
    du, dv = sobel(depth)
    valid = cv2.erode((depth > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    valid &= np.maximum(np.abs(du), np.abs(dv)) < 0.05 * np.maximum(depth, 0.1)
    valid_f = valid.astype(np.float32)
    # cv2.merge interleaves channels several times faster than np.dstack.
    interp = cv2.merge([gray_f32, gu, gv, depth])
    interp_depth = cv2.merge([du, dv, valid_f, np.zeros_like(valid_f)])
    return PreparedFrame(gray, depth, np.asarray(intrinsics, dtype=np.float64), index, timestamp_s, rgb, gray_f32,
                         interp[..., 1:3], interp, interp_depth, depth_timestamp_s=depth_timestamp_s)


def half_resolution(frame: PreparedFrame) -> PreparedFrame:
    """``frame`` at half its size (grey area-averaged, depth block-averaged, intrinsics scaled about pixel centres),
    for the refinement's coarse level; kept in ``frame.cache``."""
    hit = frame.cache.get(("half_resolution",))
    if hit is None:
        h, w = frame.gray.shape[0] // 2, frame.gray.shape[1] // 2
        fx, fy, cx, cy = frame.intrinsics
        Ks = np.array([fx / 2, fy / 2, (cx + 0.5) / 2 - 0.5, (cy + 0.5) / 2 - 0.5])
        hit = frame.cache[("half_resolution",)] = prepare_working_frame(
            shrink(frame.gray, 2, (h, w)), downsample_depth(frame.depth_m, 2), Ks, frame.index, frame.timestamp_s,
            None, frame.depth_timestamp_s)
    return hit
