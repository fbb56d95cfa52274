"""Tests for cemslam.frontend.protocol: both front ends satisfy `FrontEnd`; `make_frontend` picks by name."""

from __future__ import annotations

import inspect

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
    fe = make_frontend(OdometryConfig(flow_source=kind.name), o3d_config)
    assert isinstance(fe, FrontEnd)
    assert fe.uses_flow is kind.uses_flow
    assert isinstance(fe, RgbdOdometry if kind.uses_flow else Open3dOdometry)
    assert fe.config.flow_source == kind.name
    if not kind.uses_flow:
        assert fe.o3d_config is o3d_config
