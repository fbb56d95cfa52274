"""Which front end a run tracks with, how the report names it, and the process-wide thread settings."""

from __future__ import annotations

from cemslam.config import Config
from cemslam.frontend.odometry import RgbdOdometry
from cemslam.frontend.odometry_open3d import OPEN3D_SOURCES, Open3dOdometry

FrontEnd = RgbdOdometry | Open3dOdometry
"""What the `Tracker` tracks with: ``prepare``, ``prepare_working``, ``track``, ``track_with_flow``, ``refine``."""


def make_odometry(config: Config) -> FrontEnd:
    """The front end of ``config.frontend.flow_source``: ours (classical, cemnet, ...) or an Open3D peer."""
    if config.frontend.flow_source in OPEN3D_SOURCES:
        return Open3dOdometry(config.frontend, config.open3d)
    return RgbdOdometry(config.frontend)


def frontend_name(config: Config) -> str:
    """The report's one-line description of the front end of ``config``."""
    fc = config.frontend
    if fc.flow_source == "open3d_legacy":
        return "open3d_legacy: Open3D compute_rgbd_odometry, RGBDOdometryJacobianFromHybridTerm"
    if fc.flow_source == "open3d_tensor":
        return "open3d_tensor: Open3D t.pipelines.odometry.rgbd_odometry_multi_scale, Method.Hybrid"
    flow = f"DIS {fc.flow.preset}" if fc.flow_source == "classical" else f"CeMNet Net_OF ({fc.checkpoint or 'bundled'})"
    if fc.flow_source == "cemnet2":
        flow = f"CeMNet^2 Net_OF + Net_SEG static layer ({fc.checkpoint or 'bundled'})"
    refine = " + photometric/depth refinement" if fc.photometric_iterations > 0 else ""
    return f"{fc.flow_source}: {flow} flow -> motion-field IRLS{refine}"


def apply_runtime(config: Config) -> None:
    """Apply `RuntimeConfig` (thread counts) to torch and OpenCV."""
    import cv2
    import torch

    torch.set_num_threads(config.runtime.torch_threads)
    cv2.setNumThreads(config.runtime.opencv_threads)
