"""Images the viewer logs besides the frames themselves: the flow as colours or arrows, JPEG coding."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["flow_arrows", "flow_to_rgb", "jpeg"]


def _check_flow(flow: np.ndarray) -> None:
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (h, w, 2) pixels, got shape {flow.shape}")


def flow_to_rgb(flow: np.ndarray, max_px: float) -> np.ndarray:
    """The flow as an HSV-coded image: hue = direction, brightness = length (full at ``max_px``), full saturation.

    Args:
        flow: (h, w, 2) pixels (u, v); non-finite vectors are shown black.
        max_px: length shown at full brightness, pixels (> 0).

    Returns:
        (h, w, 3) uint8 RGB.
    """
    _check_flow(flow)
    if not max_px > 0:
        raise ValueError(f"max_px must be > 0, got {max_px}")
    f = np.where(np.isfinite(flow).all(axis=2, keepdims=True), flow, 0.0).astype(np.float32)
    length, angle = cv2.cartToPolar(f[..., 0], f[..., 1], angleInDegrees=True)
    hsv = np.empty(f.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = (angle * 0.5).astype(np.uint8) % 180  # OpenCV's hue: 0-179 for 0-358 degrees
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(length * (255.0 / max_px), 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def flow_arrows(flow: np.ndarray, stride_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The flow subsampled on a grid for arrows: origins and vectors of the finite vectors, every ``stride_px``.

    Args:
        flow: (h, w, 2) pixels (u, v).
        stride_px: grid spacing, pixels (>= 1); the grid starts half a spacing in.

    Returns:
        (N, 2) origins (u, v) pixels (pixel centres) and (N, 2) vectors pixels, float32.
    """
    _check_flow(flow)
    if stride_px < 1:
        raise ValueError(f"stride_px must be >= 1, got {stride_px}")
    h, w = flow.shape[:2]
    v, u = np.mgrid[stride_px // 2: h: stride_px, stride_px // 2: w: stride_px]
    vectors = flow[v, u].reshape(-1, 2).astype(np.float32)
    origins = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float32) + 0.5
    ok = np.isfinite(vectors).all(axis=1)
    return origins[ok], vectors[ok]


def jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """(h, w, 3) uint8 RGB as JPEG bytes of ``quality`` (1-100)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (h, w, 3) uint8, got {rgb.shape} {rgb.dtype}")
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return data.tobytes()
