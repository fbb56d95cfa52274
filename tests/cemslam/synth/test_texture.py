"""Tests of `cemslam.synth.texture`: anti-aliased band coverage and the solid texture."""

from __future__ import annotations

import numpy as np

from cemslam.synth.texture import SolidTexture, band_coverage


def _cov(u: float, footprint: float, duty: float = 0.2, period: float = 1.0) -> float:
    return float(band_coverage(np.array([u]), np.array([duty]), np.array([period]), np.array([footprint]))[0])


def test_band_coverage_known_values() -> None:
    assert _cov(0.1, 1e-9) == 1.0  # inside the band [0, 0.2)
    assert _cov(0.6, 1e-9) == 0.0  # outside
    assert _cov(3.1, 1e-9) == 1.0  # periodic
    assert _cov(0.15, 0.1) == 1.0  # 0.05 m inside the edge at 0.2: 0.5 + 0.05 / 0.1
    assert abs(_cov(0.15, 0.2) - 0.75) < 1e-12
    assert abs(_cov(0.25, 0.2) - 0.25) < 1e-12  # 0.05 m outside
    assert abs(_cov(0.15, 0.2, period=2.0) - 1.0) < 1e-12  # distances scale with the period (0.1 m inside)


def _shade(tex: SolidTexture, p: np.ndarray, footprint: float, period: float = 0.0) -> np.ndarray:
    n = len(p)
    f32 = np.float32
    return tex.shade(
        p.astype(f32),
        np.full(n, footprint, dtype=f32),
        np.tile(np.array([0.8, 0.2, 0.1], dtype=f32), (n, 1)),
        np.tile(np.array([0.2, 0.4, 0.9], dtype=f32), (n, 1)),
        np.tile(np.array([1.0, 0.0, 0.0], dtype=f32), (n, 1)),
        np.full(n, period, dtype=f32),
        np.full(n, 0.25, dtype=f32),
        np.zeros(n, dtype=f32),
    )


def test_wide_footprint_filters_out_all_noise() -> None:
    # Every octave fades out (cell < 1.5 footprints): luminance and colour mix stay at 0.5.
    p = np.random.default_rng(0).uniform(-2, 2, size=(50, 3))
    albedo = _shade(SolidTexture(np.random.default_rng(1)), p, footprint=10.0)
    expect = (0.5 * (np.array([0.8, 0.2, 0.1]) + np.array([0.2, 0.4, 0.9]))) * 1.05
    np.testing.assert_allclose(albedo, np.broadcast_to(expect, albedo.shape), rtol=1e-6)


def test_fine_footprint_varies_and_is_deterministic() -> None:
    p = np.random.default_rng(0).uniform(-2, 2, size=(500, 3))
    a = _shade(SolidTexture(np.random.default_rng(1)), p, footprint=1e-3)
    b = _shade(SolidTexture(np.random.default_rng(1)), p, footprint=1e-3)
    c = _shade(SolidTexture(np.random.default_rng(2)), p, footprint=1e-3)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.all(np.isfinite(a)) and np.all(a >= 0) and a[:, 0].std() > 0.02


def test_stripes_darken_inside_the_band() -> None:
    # x in the dark band [0, 0.25) of a 1 m period (stripe normal x): 60 % darker; x = 0.6: untouched.
    p = np.array([[0.1, 0.3, 0.7], [0.6, 0.3, 0.7]])
    tex = SolidTexture(np.random.default_rng(3))
    plain = _shade(tex, p, footprint=1e-4)
    striped = _shade(tex, p, footprint=1e-4, period=1.0)
    np.testing.assert_allclose(striped[0], 0.4 * plain[0], rtol=1e-6)
    np.testing.assert_allclose(striped[1], plain[1], rtol=1e-6)
