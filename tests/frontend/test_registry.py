"""Tests for cemslam.frontend.registry: the names, which use flow, the bench's default set, the report's name."""

from __future__ import annotations

import dataclasses

import pytest

from cemslam.frontend.flow_classical import ClassicalFlowConfig
from cemslam.frontend.odometry import OdometryConfig
from cemslam.frontend.registry import BENCH_DEFAULT, FRONT_ENDS, FRONTEND_METHODS, OPEN3D_METHODS, describe


def test_names() -> None:
    assert FRONTEND_METHODS == ("classical", "cemnet", "cemnet2", "open3d_legacy", "open3d_tensor")
    assert OPEN3D_METHODS == ("open3d_legacy", "open3d_tensor")
    assert BENCH_DEFAULT == ("classical", "cemnet", "open3d_legacy", "open3d_tensor")
    assert all(k.summary for k in FRONT_ENDS)
    with pytest.raises(dataclasses.FrozenInstanceError):
        FRONT_ENDS[0].name = "x"  # type: ignore[misc]


def test_config_accepts_exactly_the_registry() -> None:
    for name in FRONTEND_METHODS:
        assert OdometryConfig(method=name).method == name
    with pytest.raises(ValueError, match=r"^frontend\.method must be one of 'classical', .*, got 'orb'$"):
        OdometryConfig(method="orb")


@pytest.mark.parametrize(("kwargs", "expected"), [
    ({}, "classical: DIS fast flow -> motion-field IRLS + photometric/depth refinement"),
    ({"flow": ClassicalFlowConfig(preset="medium"), "photometric_iterations": 0},
     "classical: DIS medium flow -> motion-field IRLS"),
    ({"method": "cemnet"}, "cemnet: CeMNet Net_OF (bundled) flow -> motion-field IRLS + photometric/depth refinement"),
    ({"method": "cemnet", "checkpoint": "a.pt", "photometric_iterations": 0},
     "cemnet: CeMNet Net_OF (a.pt) flow -> motion-field IRLS"),
    ({"method": "cemnet2", "checkpoint": "b.pt"},
     "cemnet2: CeMNet^2 Net_OF + Net_SEG static layer (b.pt) flow -> motion-field IRLS + photometric/depth refinement"),
    ({"method": "open3d_legacy"}, "open3d_legacy: Open3D compute_rgbd_odometry, RGBDOdometryJacobianFromHybridTerm"),
    ({"method": "open3d_tensor"},
     "open3d_tensor: Open3D t.pipelines.odometry.rgbd_odometry_multi_scale, Method.Hybrid"),
])
def test_describe(kwargs: dict, expected: str) -> None:
    """The report's front-end name, for every front end (the strings runs have always written)."""
    assert describe(OdometryConfig(**kwargs)) == expected
