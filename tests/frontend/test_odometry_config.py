"""Tests for cemslam.frontend.odometry_config: declared limits and the depth-range rule, with dotted keys."""

from __future__ import annotations

import pytest

from cemslam.frontend import odometry
from cemslam.frontend.odometry_config import ROBUST_KERNELS, OdometryConfig


def test_defaults_are_valid_and_reexported() -> None:
    cfg = OdometryConfig()
    assert cfg.robust in ROBUST_KERNELS
    assert odometry.OdometryConfig is OdometryConfig


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"robust": "l3"}, r"^frontend\.robust must be one of 'huber', 'cauchy', 'none', got 'l3'$"),
    ({"max_width": 16}, r"^frontend\.max_width must be >= 32, got 16$"),
    ({"pixel_stride": 0}, r"^frontend\.pixel_stride must be >= 1, got 0$"),
    ({"depth_min_m": 0.0}, r"^frontend\.depth_min_m must be > 0, got 0\.0$"),
    ({"depth_check_abs_m": -0.01}, r"^frontend\.depth_check_abs_m must be >= 0, got -0\.01$"),
    ({"min_points": -1}, r"^frontend\.min_points must be >= 0, got -1$"),
    ({"min_inlier_ratio": 1.5}, r"^frontend\.min_inlier_ratio must be in \[0, 1\], got 1\.5$"),
    ({"depth_min_m": 2.0, "depth_max_m": 1.0}, r"^need frontend\.depth_min_m < frontend\.depth_max_m"),
])
def test_invalid_values_are_rejected(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        OdometryConfig(**kwargs)
