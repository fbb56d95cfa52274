"""Which front end a configuration makes, and its name in the report."""

from __future__ import annotations

from cemslam.config import load_config
from cemslam.frontend.odometry import RgbdOdometry
from cemslam.frontend.odometry_open3d import Open3dOdometry
from cemslam.slam.frontends import frontend_name, make_odometry


def test_make_odometry() -> None:
    assert isinstance(make_odometry(load_config(None, [])), RgbdOdometry)
    assert isinstance(make_odometry(load_config(None, ["frontend.method=open3d_legacy"])), Open3dOdometry)


def test_frontend_name() -> None:
    cfg = load_config(None, ["frontend.method=classical", "frontend.flow.preset=medium",
                             "frontend.photometric_iterations=0"])
    assert frontend_name(cfg) == "classical: DIS medium flow -> motion-field IRLS"
    refined = load_config(None, ["frontend.method=classical", "frontend.flow.preset=fast",
                                 "frontend.photometric_iterations=5"])
    assert frontend_name(refined) == "classical: DIS fast flow -> motion-field IRLS + photometric/depth refinement"
    seg = load_config(None, ["frontend.method=cemnet2", "frontend.photometric_iterations=0"])
    assert frontend_name(seg) == "cemnet2: CeMNet^2 Net_OF + Net_SEG static layer (bundled) flow -> motion-field IRLS"
    assert frontend_name(load_config(None, ["frontend.method=open3d_tensor"])).startswith("open3d_tensor: Open3D t.")


def test_every_registry_front_end_is_built_and_named_by_the_frontend_package() -> None:
    from cemslam.frontend.protocol import FrontEnd
    from cemslam.frontend.registry import FRONT_ENDS, describe

    for kind in FRONT_ENDS:
        cfg = load_config(None, [f"frontend.method={kind.name}"])
        fe = make_odometry(cfg)
        assert isinstance(fe, FrontEnd) and fe.uses_flow is kind.uses_flow
        assert frontend_name(cfg) == describe(cfg.frontend)
        assert frontend_name(cfg).startswith(f"{kind.name}: ")


def test_colour_factor_is_the_front_ends_working_factor_except_for_rgb_only() -> None:
    from cemslam.slam.frontends import colour_factor

    assert colour_factor(load_config(None, []), 640) == 2  # frontend.max_width 320
    assert colour_factor(load_config(None, ["frontend.max_width=160"]), 640) == 4
    assert colour_factor(load_config(None, []), 320) == 1
    o3d = ["frontend.method=open3d_tensor", "open3d.max_width=640", "frontend.max_width=160"]
    assert colour_factor(load_config(None, o3d), 640) == 1  # the Open3D peer's own working width
    # RGB-only: the depth network reads the full-resolution colour.
    assert colour_factor(load_config(None, ["dataset.rgb_only=true"]), 640) == 1
