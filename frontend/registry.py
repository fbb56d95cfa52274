"""The front ends a run can use, by name (``frontend.method``): the one list behind the config check,
``cemslam run --frontend``, ``cemslam bench --frontends`` and the run report.

Names with ``uses_flow`` are flow sources of our two-frame front end (`cemslam.frontend.odometry.RgbdOdometry`);
the others are direct methods without flow (`cemslam.frontend.odometry_open3d.Open3dOdometry`).
`cemslam.frontend.protocol.make_frontend` builds the one a config names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cemslam.frontend.odometry import OdometryConfig


@dataclass(frozen=True)
class FrontEndKind:
    """One front end a run can use."""

    name: str
    """Its ``frontend.method`` value."""
    uses_flow: bool
    """Dense flow between the two frames feeds the estimate (the front end's ``uses_flow``)."""
    summary: str
    """What it is, in a few words."""
    bench_default: bool
    """Part of the default set of ``cemslam bench``."""


FRONT_ENDS = (
    FrontEndKind("classical", True, "OpenCV DIS flow -> motion-field IRLS", True),
    FrontEndKind("cemnet", True, "the learned Net_OF flow -> motion-field IRLS", True),
    FrontEndKind("cemnet2", True, "CeMNet^2: Net_OF + Net_SEG, moving objects segmented out", False),
    FrontEndKind("open3d_legacy", False, "Open3D's hybrid RGB-D odometry, legacy pipeline", True),
    FrontEndKind("open3d_tensor", False, "Open3D's hybrid RGB-D odometry, tensor pipeline", True),
)
"""Every front end, in the order of ``--help`` and of the bench."""

FRONTEND_METHODS = tuple(k.name for k in FRONT_ENDS)
"""Every ``frontend.method`` value."""

OPEN3D_METHODS = tuple(k.name for k in FRONT_ENDS if not k.uses_flow)
"""The ``frontend.method`` values served by `Open3dOdometry` (no flow)."""

BENCH_DEFAULT = tuple(k.name for k in FRONT_ENDS if k.bench_default)
"""The front ends ``cemslam bench`` compares when none are named."""


def describe(config: OdometryConfig) -> str:
    """One line naming the front end of ``config`` and its method (the ``frontend.name`` of a run report)."""
    if config.method == "open3d_legacy":
        return "open3d_legacy: Open3D compute_rgbd_odometry, RGBDOdometryJacobianFromHybridTerm"
    if config.method == "open3d_tensor":
        return "open3d_tensor: Open3D t.pipelines.odometry.rgbd_odometry_multi_scale, Method.Hybrid"
    checkpoint = config.checkpoint or "bundled"
    if config.method == "classical":
        flow = f"DIS {config.flow.preset}"
    elif config.method == "cemnet2":
        flow = f"CeMNet^2 Net_OF + Net_SEG static layer ({checkpoint})"
    else:
        flow = f"CeMNet Net_OF ({checkpoint})"
    refine = " + photometric/depth refinement" if config.photometric_iterations > 0 else ""
    return f"{config.method}: {flow} flow -> motion-field IRLS{refine}"
