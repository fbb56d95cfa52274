"""`Undistorter`: images distorted with known coefficients (OpenCV's model) come back undistorted.

The distorted test images are made the way a lens makes them: distorted pixel ``u_d`` shows what the ideal
(pinhole) image shows at ``undistort(u_d)``, computed with ``cv2.undistortPoints`` iterated to convergence.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.io.tum import TumSequence
from cemslam.io.undistort import Undistorter, distortion_report, make_undistorter

W, H = 320, 240
K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
DIST = (0.1, -0.05, 0.002, -0.001)
"""k1 k2 p1 p2: moves the image interior by up to ~5 px."""
FR1_LIKE = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
"""TUM fr1's k1 k2 p1 p2 k3."""


def _distortion_maps(coefficients: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 x and y: the ideal-image pixel each distorted pixel sees."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    ideal = cv2.undistortPoints(pts, K, np.array(coefficients), R=None, P=K, criteria=criteria).reshape(H, W, 2)
    return ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32)


def _smooth_image() -> np.ndarray:
    """(H, W, 3) uint8: sinusoids of 40-64 px wavelength (at most ~9 grey levels per pixel, curvature ~1.5 per px^2)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    chans = [127.5 + 60.0 * np.sin(2 * np.pi * u / 40.0) * np.cos(2 * np.pi * v / 48.0),
             127.5 + 60.0 * np.sin(2 * np.pi * (u + v) / 64.0),
             127.5 + 60.0 * np.cos(2 * np.pi * v / 44.0)]
    return np.clip(np.rint(np.stack(chans, axis=-1)), 0, 255).astype(np.uint8)


def _blocky_depth(dtype: type = np.float32) -> np.ndarray:
    """(H, W) depth of 16x16 px blocks, each one of 1.0, 1.7, 2.3 m or 0 (no reading)."""
    rng = np.random.default_rng(3)
    levels = np.array([0.0, 1.0, 1.7, 2.3])
    blocks = levels[rng.integers(0, 4, size=(H // 16, W // 16))]
    depth = np.kron(blocks, np.ones((16, 16)))
    return (depth * 5000).astype(np.uint16) if dtype is np.uint16 else depth.astype(np.float32)


def _interior(margin: int = 20) -> tuple[slice, slice]:
    return slice(margin, H - margin), slice(margin, W - margin)


@pytest.mark.parametrize("coefficients", [DIST, FR1_LIKE])
def test_colour_round_trip(coefficients: tuple[float, ...]) -> None:
    """Distorted then undistorted matches the original in the interior within 3 grey levels.

    The bound: each of the two bilinear resamplings errs by at most curvature / 8 ~ 0.2 grey levels on these
    sinusoids, OpenCV's 1/32 px fixed-point coordinates by gradient / 64 ~ 0.15, and each rounding to uint8 by
    0.5: about 1.2 in all (measured: at most 1, mean 0.08). The distortion itself moves the interior by up to ~5 px,
    i.e. differences of ~35 grey levels without undistortion (checked: > 20) and ~65 with the coefficients' signs
    flipped, so a wrong or missing undistortion fails.
    """
    image = _smooth_image()
    mx, my = _distortion_maps(coefficients)
    distorted = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    out = Undistorter(K, coefficients, W, H).rgb(distorted)
    assert out.shape == image.shape and out.dtype == np.uint8
    inner = _interior()
    err = np.abs(out[inner].astype(int) - image[inner].astype(int))
    assert err.max() <= 3
    assert np.abs(distorted[inner].astype(int) - image[inner].astype(int)).max() > 20


def test_colour_outside_the_image_repeats_the_edge() -> None:
    """No black corners: a uniform image stays uniform (its corners map outside the image)."""
    out = Undistorter(K, DIST, W, H).rgb(np.full((H, W, 3), 200, np.uint8))
    assert np.all(out == 200)


def test_pinhole_intrinsics_are_kept() -> None:
    """A point projected by the distorted camera lands, after undistortion, where the pinhole K puts it."""
    und = Undistorter(K, DIST, W, H)
    X = np.array([[0.21, -0.13, 1.0]])  # camera frame, metres
    (ud,) = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.array(DIST))[0].reshape(-1, 2)
    ideal = (K @ X[0])[:2] / X[0, 2]
    # The undistorted image at the ideal pixel reads the distorted image at the distorted pixel.
    c, r = np.rint(ideal).astype(int)
    assert np.allclose([und._map_x[r, c], und._map_y[r, c]], ud + ([c, r] - ideal), atol=0.05)


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_depth_nearest_keeps_values_and_holes(dtype: type) -> None:
    """Nearest neighbour: every output depth is an input depth (no blends at depth edges), holes stay 0, pixels
    from outside the image are 0, and the round trip gives the original back away from block edges."""
    depth = _blocky_depth(dtype)
    mx, my = _distortion_maps(DIST)
    distorted = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    und = Undistorter(K, DIST, W, H)
    out = und.depth(distorted)
    assert out.dtype == depth.dtype and out.shape == depth.shape
    assert set(np.unique(out)) <= set(np.unique(distorted))  # only values of the input: nothing blended
    # Each output pixel is exactly the input pixel its map coordinate rounds to, 0 when that is outside.
    xi, yi = np.rint(und._map_x).astype(int), np.rint(und._map_y).astype(int)
    inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
    assert 0.9 < inside.mean() < 1.0  # (the corners map outside the image)
    expected = np.zeros_like(distorted)
    expected[inside] = distorted[yi[inside], xi[inside]]
    assert np.array_equal(out, expected)
    assert np.all(out[~inside] == 0)
    # Holes stay holes: an output pixel is 0 exactly where its source is 0 or outside.
    assert np.array_equal(out == 0, ~inside | (expected == 0))
    # Round trip: nearest twice moves a pixel by at most one, so only pixels next to block edges may differ
    # (measured: none; without the undistortion 94% match).
    inner = _interior()
    assert np.mean(out[inner] == depth[inner]) > 0.99


def test_no_distortion_is_no_remap() -> None:
    assert make_undistorter(K, (), W, H) is None
    assert make_undistorter(K, (0.0, 0.0, 0.0, 0.0, 0.0), W, H) is None
    assert make_undistorter(K, DIST, W, H) is not None
    assert distortion_report(()) == {"undistorted": False, "coefficients": {}}
    assert distortion_report(DIST) == {"undistorted": True,
                                       "coefficients": {"k1": 0.1, "k2": -0.05, "p1": 0.002, "p2": -0.001}}


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="camera_matrix must be"):
        Undistorter(np.eye(2), DIST, W, H)
    with pytest.raises(ValueError, match="distortion coefficients"):
        Undistorter(K, (0.1, 0.2, 0.3), W, H)
    with pytest.raises(ValueError, match="maps are for 320x240"):
        Undistorter(K, DIST, W, H).rgb(np.zeros((10, 10, 3), np.uint8))


def _write_calibration(root: Path, values: list[float]) -> None:
    (root / "calibration.txt").write_text(" ".join(f"{v:g}" for v in values) + "\n")


def test_sequence_frames_are_undistorted(tmp_path: Path, copy_sample) -> None:  # noqa: ANN001
    """Every frame read (`frame`, `frames`) is undistorted by the calibration's coefficients; the pinhole intrinsics
    stay as given; all-zero coefficients read bit-identically to four values."""
    root = copy_sample(tmp_path / "seq", 3)
    plain = TumSequence(root)
    raw = [plain.frame(i) for i in range(3)]
    assert plain.undistorter is None and plain.distortion == ()
    fx, fy, cx, cy = plain.intrinsics.as_array()

    _write_calibration(root, [fx, fy, cx, cy, *DIST])
    seq = TumSequence(root)
    assert seq.intrinsics.as_array().tolist() == [fx, fy, cx, cy]
    assert seq.distortion == DIST
    und = Undistorter(seq.intrinsics.matrix(), DIST, seq.intrinsics.width, seq.intrinsics.height)
    for f, r in zip([seq.frame(0), *list(seq.frames())], [raw[0], *raw], strict=True):
        assert np.array_equal(f.rgb, und.rgb(r.rgb)) and not np.array_equal(f.rgb, r.rgb)
        assert f.depth_m is not None and r.depth_m is not None
        assert np.array_equal(f.depth_m, und.depth(r.depth_m))

    _write_calibration(root, [fx, fy, cx, cy, 0, 0, 0, 0, 0])
    zero = TumSequence(root)
    assert zero.undistorter is None
    for f, r in zip(zero.frames(), raw, strict=True):
        assert np.array_equal(f.rgb, r.rgb) and f.depth_m is not None and np.array_equal(f.depth_m, r.depth_m)
