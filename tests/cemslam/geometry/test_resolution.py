"""Tests for cemslam.geometry.resolution: the shrink factor, block-averaged depth, intrinsics at working size."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.geometry.resolution import downsample_depth, shrink, working_factor, working_resolution


def test_downsample_depth_blocks() -> None:
    d = np.array(
        [[1.0, 1.2, 2.0, 0.0], [1.0, 1.2, 0.0, 0.0], [3.0, 3.0, 1.0, 5.0], [3.0, 0.0, 1.0, 1.0]], np.float32
    )
    out = downsample_depth(d, 2, max_spread_m=0.5)
    # block (0,0): mean 1.1; (0,1): 1 of 4 valid -> 0; (1,0): 3 of 4 valid, mean 3; (1,1): spread 4 m -> 0
    assert np.allclose(out, [[1.1, 0.0], [3.0, 0.0]])


def _block_average(d: np.ndarray, f: int, max_spread_m: float) -> np.ndarray:
    """`downsample_depth` written out block by block (float32 sums in the block's row-major order)."""
    out = np.zeros((d.shape[0] // f, d.shape[1] // f), np.float32)
    for y in range(out.shape[0]):
        for x in range(out.shape[1]):
            block = d[y * f : (y + 1) * f, x * f : (x + 1) * f].ravel()
            valid = block[block > 0]
            total = np.float32(0.0)
            for q in block:
                total = np.float32(total + q)
            if valid.size > 0.5 * f * f and float(np.float32(valid.max() - valid.min())) <= max_spread_m:
                out[y, x] = np.float32(total / np.float32(valid.size))
    return out


@pytest.mark.parametrize("f", [1, 2, 3, 4])
def test_downsample_depth_is_the_block_average_to_the_bit(f: int) -> None:
    rng = np.random.default_rng(f)
    d = rng.uniform(0.3, 4.0, size=(4 * f + 3, 5 * f + 2)).astype(np.float32)  # (edges that no block covers)
    d[rng.random(d.shape) < 0.3] = 0.0
    d[: 2 * f, : 2 * f] = np.float32(2.0) + rng.uniform(0, 0.05, size=(2 * f, 2 * f)).astype(np.float32)  # (smooth)
    got = downsample_depth(d, f, max_spread_m=0.5)
    assert got.dtype == np.float32
    assert np.array_equal(got.view(np.uint32), _block_average(d, f, 0.5).view(np.uint32))
    assert np.count_nonzero(got) > 0 and np.count_nonzero(got == 0) > 0  # (both outcomes are tested)


def test_working_factor() -> None:
    assert working_factor(640, 320) == 2
    assert working_factor(320, 320) == 1
    assert working_factor(100, 320) == 1
    assert working_factor(1280, 320) == 4


def test_working_resolution_scales_intrinsics_about_pixel_centres() -> None:
    rgb = np.zeros((8, 8, 3), np.uint8)
    depth = np.full((8, 8), 2.0, np.float32)
    d, K, f = working_resolution(rgb, depth, np.array([100.0, 110.0, 3.5, 3.5]), max_width=4)
    assert f == 2 and d.shape == (4, 4) and np.allclose(d, 2.0)
    # the image centre (3.5 at full size) stays the centre (1.5 at half size)
    assert np.allclose(K, [50.0, 55.0, 1.5, 1.5])
    assert shrink(rgb, f, d.shape).shape == (4, 4, 3)
    assert shrink(rgb, 1, d.shape) is rgb


def test_working_resolution_rejects_bad_inputs() -> None:
    rgb = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="rgb"):
        working_resolution(rgb[..., 0], np.zeros((8, 8), np.float32), np.ones(4), 4)
    with pytest.raises(ValueError, match="depth_m"):
        working_resolution(rgb, np.zeros((4, 8), np.float32), np.ones(4), 4)
    with pytest.raises(ValueError, match="intrinsics"):
        working_resolution(rgb, np.zeros((8, 8), np.float32), np.ones(3), 4)


def test_working_resolution_takes_colour_already_at_the_working_size() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (8, 12, 3), dtype=np.uint8)
    depth = rng.uniform(1, 2, (8, 12)).astype(np.float32)
    K = np.array([100.0, 110.0, 5.5, 3.5])
    d_full, K_full, f = working_resolution(rgb, depth, K, max_width=6)
    small = shrink(rgb, f, d_full.shape)
    d_small, K_small, f_small = working_resolution(small, depth, K, max_width=6)
    assert f == f_small == 2 and small.shape == (4, 6, 3)
    np.testing.assert_array_equal(d_small, d_full)
    np.testing.assert_array_equal(K_small, K_full)
    assert shrink(small, f, d_small.shape) is small
    with pytest.raises(ValueError, match=r"already shrunk to \(4, 6\)"):
        working_resolution(rgb[:6, :9], depth, K, max_width=6)
    with pytest.raises(ValueError, match="rgb must be"):  # no working size to take at factor 1
        working_resolution(small, depth, K, max_width=12)
