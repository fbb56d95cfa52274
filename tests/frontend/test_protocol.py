"""Tests for cemslam.frontend.protocol: both front ends satisfy `FrontEnd`; `make_frontend` picks by name."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from cemslam.frontend.odometry import OdometryConfig, RgbdOdometry
from cemslam.frontend.odometry_open3d import Open3dOdometry, Open3dOdometryConfig
from cemslam.frontend.protocol import FrontEnd, make_frontend
from cemslam.frontend.registry import FRONT_ENDS

_METHODS = ("prepare", "prepare_working", "track", "track_with_flow", "refine")


@pytest.mark.parametrize("cls", [RgbdOdometry, Open3dOdometry])
def test_classes_have_the_protocol_signatures(cls: type) -> None:
    """Same methods with the same parameters (names, order, defaults) as the protocol."""
    for name in _METHODS:
        want = inspect.signature(getattr(FrontEnd, name)).parameters
        got = inspect.signature(getattr(cls, name)).parameters
        assert [(p.name, p.default) for p in got.values()] == [(p.name, p.default) for p in want.values()], name
    assert isinstance(cls.uses_flow, bool)


@pytest.mark.parametrize("kind", FRONT_ENDS, ids=lambda k: k.name)
def test_make_frontend(kind) -> None:  # noqa: ANN001
    """Every registry name builds a `FrontEnd` whose ``uses_flow`` is the registry's."""
    if kind.name.startswith("cemnet"):
        pytest.importorskip("torch")
    o3d_config = Open3dOdometryConfig(max_width=320)
    fe = make_frontend(OdometryConfig(method=kind.name), o3d_config)
    assert isinstance(fe, FrontEnd)
    assert fe.uses_flow is kind.uses_flow
    assert isinstance(fe, RgbdOdometry if kind.uses_flow else Open3dOdometry)
    assert fe.config.method == kind.name
    if not kind.uses_flow:
        assert fe.o3d_config is o3d_config


@pytest.mark.parametrize("source", ["classical", "open3d_tensor"])
@pytest.mark.parametrize("max_width", [128, 64, 32])
def test_working_factor_of_is_the_factor_prepare_shrinks_by(source: str, max_width: int) -> None:
    import cv2

    from cemslam.frontend.protocol import working_factor_of
    from cemslam.geometry.resolution import shrink

    cfg, o3d_cfg = OdometryConfig(method=source, max_width=max_width), Open3dOdometryConfig(max_width=max_width)
    fe = make_frontend(cfg, o3d_cfg)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    depth = rng.uniform(1, 2, (96, 128)).astype(np.float32)
    K = np.array([120.0, 120.0, 63.5, 47.5])
    f = working_factor_of(cfg, o3d_cfg, 128)
    assert f == 128 // max_width
    full = fe.prepare(rgb, depth, K)
    assert full.gray.shape == (96 // f, 128 // f)
    # The same frame with its colour already at the working size: that colour, and its grey.
    small = shrink(rgb, f, full.gray.shape)
    pre = fe.prepare(small, depth, K)
    np.testing.assert_array_equal(pre.depth_m, full.depth_m)
    np.testing.assert_array_equal(pre.intrinsics, full.intrinsics)
    np.testing.assert_array_equal(pre.rgb, small)
    np.testing.assert_array_equal(pre.gray, cv2.cvtColor(small, cv2.COLOR_RGB2GRAY))
