"""Preparing a frame at working resolution: gradients, depth validity, shrinking."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.frontend.frame_preparation import half_resolution, prepare_frame, prepare_working_frame, sobel
from cemslam.frontend.odometry_config import OdometryConfig

K = np.array([100.0, 100.0, 39.5, 29.5])


def test_sobel_of_a_ramp_is_its_slope_inside() -> None:
    v, u = np.mgrid[0:20, 0:30]
    du, dv = sobel((2.0 * u - 0.5 * v).astype(np.float32))
    assert du.dtype == np.float32 and du.shape == (20, 30)
    np.testing.assert_allclose(du[1:-1, 1:-1], 2.0, atol=1e-5)
    np.testing.assert_allclose(dv[1:-1, 1:-1], -0.5, atol=1e-5)


def test_prepare_working_frame_fills_the_interpolation_arrays() -> None:
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (60, 80), dtype=np.uint8)
    depth = np.full((60, 80), 2.0, np.float32)
    depth[30:, 40] = 0.0  # a hole: its neighbours' depth gradients are not valid
    depth[:10, :] = 4.0  # a step: not smooth
    f = prepare_working_frame(gray, depth, K, index=3, timestamp_s=1.5, depth_timestamp_s=1.52)
    assert (f.index, f.timestamp_s, f.depth_timestamp_s) == (3, 1.5, 1.52)
    assert f.intrinsics.dtype == np.float64
    assert f.interp.shape == (60, 80, 4) and f.interp_depth.shape == (60, 80, 4)
    np.testing.assert_array_equal(f.interp[..., 0], gray.astype(np.float32))
    np.testing.assert_array_equal(f.interp[..., 3], depth)
    np.testing.assert_array_equal(f.grad, f.interp[..., 1:3])
    valid = f.interp_depth[..., 2]
    assert valid[30:, 39:42].max() == 0.0 and valid[9:11, 20].max() == 0.0
    assert valid[20, 20] == 1.0 and valid[45, 20] == 1.0
    with pytest.raises(ValueError, match="uint8 gray"):
        prepare_working_frame(gray.astype(np.float32), depth, K)
    with pytest.raises(ValueError, match="same size"):
        prepare_working_frame(gray, depth[:-1], K)


def test_prepare_frame_shrinks_to_max_width() -> None:
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    depth = np.full((96, 128), 1.5, np.float32)
    f = prepare_frame(OdometryConfig(max_width=64), rgb, depth, np.array([120.0, 120.0, 63.5, 47.5]), 7, 2.0)
    assert f.gray.shape == (48, 64) and f.rgb is not None and f.rgb.shape == (48, 64, 3)
    assert f.depth_m.shape == (48, 64) and f.index == 7 and f.timestamp_s == 2.0
    np.testing.assert_allclose(f.intrinsics[:2], [60.0, 60.0])


def test_half_resolution_halves_images_and_intrinsics_about_pixel_centres() -> None:
    """A point's half-resolution pixel is ``(u + 0.5) / 2 - 0.5`` of its working pixel; the frame is kept."""
    rng = np.random.default_rng(1)
    gray = rng.integers(0, 256, (60, 80), dtype=np.uint8)
    depth = np.full((60, 80), 2.0, np.float32)
    f = prepare_working_frame(gray, depth, K, index=7, timestamp_s=2.0, depth_timestamp_s=2.01)
    half = half_resolution(f)
    assert half.gray.shape == (30, 40) and half.depth_m.shape == (30, 40)
    assert (half.index, half.timestamp_s, half.depth_timestamp_s) == (7, 2.0, 2.01)
    np.testing.assert_allclose(half.gray[3, 5], gray[6:8, 10:12].mean(), atol=0.5)
    np.testing.assert_allclose(half.depth_m, 2.0)
    P = np.array([0.3, -0.2, 2.5])
    u, v = K[0] * P[0] / P[2] + K[2], K[1] * P[1] / P[2] + K[3]
    fx, fy, cx, cy = half.intrinsics
    np.testing.assert_allclose([fx * P[0] / P[2] + cx, fy * P[1] / P[2] + cy], [(u + 0.5) / 2 - 0.5, (v + 0.5) / 2 - 0.5])
    assert half_resolution(f) is half
