"""Tests of `cemslam.synth.config.SynthConfig`: derived defaults, normalisation and validation."""

from __future__ import annotations

import pytest

from cemslam.synth import DEPTH_SCALE
from cemslam.synth.config import SynthConfig


def test_derived_intrinsics() -> None:
    assert SynthConfig().intrinsics() == (292.5, 292.5, 160.0, 120.0)
    assert SynthConfig(width=640, height=480).intrinsics() == (585.0, 585.0, 320.0, 240.0)
    assert SynthConfig(fx=300.0, cy=100.5).intrinsics() == (300.0, 300.0, 160.0, 100.5)
    assert DEPTH_SCALE == 5000.0


def test_normalises_tuples() -> None:
    c = SynthConfig(blackout=[2.0, 5.0], whip_pan=[1, 3], motion_freq_hz=[1, 2], moving_object_size_m=[0.1, 0.2])  # type: ignore[arg-type]
    assert c.blackout == (2, 5) and type(c.blackout[0]) is int
    assert c.whip_pan == (1, 3)
    assert c.motion_freq_hz == (1.0, 2.0) and type(c.motion_freq_hz[0]) is float
    assert c.moving_object_size_m == (0.1, 0.2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 4},
        {"fx": -1.0},
        {"n_frames": 0},
        {"rgb_format": "bmp"},
        {"jpeg_quality": 101},
        {"motion_freq_hz": (0.3, 0.1)},
        {"motion_freq_hz": (0.1, 15.0)},  # not below fps / 2
        {"moving_object_size_m": (0.3, 0.2)},
        {"depth_max_m": 13.2},  # beyond the uint16 range at 5000 per metre
        {"supersample": 5},
        {"blackout": (3, 3)},
        {"whip_pan_deg": 0.0},
    ],
)
def test_invalid_fields(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SynthConfig(**kwargs)  # type: ignore[arg-type]


def test_validate_after_change() -> None:
    c = SynthConfig()
    c.validate()
    c.seed = -1
    with pytest.raises(ValueError, match="seed"):
        c.validate()
    c.seed, c.fx = 0, None
    with pytest.raises(ValueError, match="^fx must be a number, got None$"):
        c.validate()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"width": 4}, r"^width must be >= 8, got 4$"),
    ({"width": 320.5}, r"^width must be an integer, got 320\.5$"),
    ({"fps": float("inf")}, r"^fps must be a finite number > 0, got inf$"),
    ({"depth_max_m": 13.2}, r"^depth_max_m must be in \(0, 13\.107\], got 13\.2$"),
    ({"motion_freq_hz": (0.0, 0.1)}, r"^motion_freq_hz items must be > 0, got \(0\.0, 0\.1\)$"),
    ({"motion_freq_hz": (0.1, 15.0)}, r"^motion_freq_hz must satisfy 0 < low <= high < fps/2, got \(0\.1, 15\.0\)$"),
    ({"moving_object_size_m": (0.3, 0.2)}, r"^moving_object_size_m must satisfy 0 < low <= high <= 1"),
    ({"blackout": (-1, 3)}, r"^blackout items must be >= 0, got \(-1, 3\)$"),
    ({"whip_pan": (4, 2)}, r"^whip_pan must be None or \(start, end\) frames with 0 <= start < end, got \(4, 2\)$"),
    ({"blackout": (1.5, 3)}, r"^blackout must be a tuple \(an integer, an integer\) or None"),
])
def test_messages(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SynthConfig(**kwargs)  # type: ignore[arg-type]
