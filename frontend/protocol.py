"""`FrontEnd`: what the pipeline tracks with, and `make_frontend`, the one place that picks the class for a name
(and `working_factor_of`, the size it works at).

Two classes satisfy it: `RgbdOdometry` (flow -> motion-field IRLS -> refinement, ``uses_flow`` True) and
`Open3dOdometry` (Open3D's direct hybrid odometry, ``uses_flow`` False). The names are listed in
`cemslam.frontend.registry`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from cemslam.frontend.odometry import Odometry, OdometryConfig, PreparedFrame, RgbdOdometry
from cemslam.frontend.odometry_open3d import Open3dOdometry, Open3dOdometryConfig
from cemslam.frontend.registry import OPEN3D_METHODS
from cemslam.geometry.resolution import working_factor


@runtime_checkable
class FrontEnd(Protocol):
    """A two-frame RGB-D front end: `prepare` each frame once, then `track` any pair of prepared frames."""

    config: OdometryConfig
    """Its settings (``method`` names it)."""
    uses_flow: bool
    """True: `track` computes dense flow, so a caller may compute it ahead (``make_flow(config)``) and call
    `track_with_flow`. False: a direct method; `track_with_flow` ignores the flow."""

    def prepare(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                timestamp_s: float = 0.0, depth_timestamp_s: float | None = None) -> PreparedFrame:
        """The frame ``rgb`` (H, W, 3) uint8, ``depth_m`` (H, W) float32 metres (0 = invalid), ``intrinsics`` (4,)
        ``fx, fy, cx, cy`` pixels, all at full resolution, brought to the working resolution. ``rgb`` may also come
        already shrunk to the working size, (H / f, W / f, 3) for the factor f of `working_factor_of` (a reader's
        reduced decode)."""
        ...

    def prepare_working(self, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                        timestamp_s: float = 0.0, rgb: np.ndarray | None = None,
                        depth_timestamp_s: float | None = None) -> PreparedFrame:
        """A frame from images already at working resolution: ``gray`` (h, w) uint8, ``depth_m`` (h, w) float32
        metres (0 = invalid), ``intrinsics`` (4,) pixels at that size, ``rgb`` (h, w, 3) uint8 or None."""
        ...

    def track(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur_init: np.ndarray | None = None) -> Odometry:
        """The camera motion ``T_ref_cur`` (4, 4) from ``ref`` to ``cur`` (``T_ref_cur_init``: (4, 4) guess)."""
        ...

    def track_with_flow(self, ref: PreparedFrame, cur: PreparedFrame, flow: np.ndarray,
                        T_ref_cur_init: np.ndarray | None = None, dynamic_mask: np.ndarray | None = None) -> Odometry:
        """`track` with a given flow: (h, w, 2) float32 pixels, ``ref`` to ``cur``; ``dynamic_mask`` (h, w) bool."""
        ...

    def refine(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur_init: np.ndarray) -> Odometry:
        """`track` from a good initial guess ``T_ref_cur_init`` (4, 4) (keyframe edges)."""
        ...


def working_factor_of(config: OdometryConfig, o3d_config: Open3dOdometryConfig | None, width: int) -> int:
    """The integer factor by which the `make_frontend` front end's `prepare` shrinks a frame ``width`` pixels wide
    (`cemslam.geometry.resolution.working_factor` of its ``max_width``)."""
    if config.method in OPEN3D_METHODS:
        return working_factor(width, (o3d_config or Open3dOdometryConfig()).max_width)
    return working_factor(width, config.max_width)


def make_frontend(config: OdometryConfig, o3d_config: Open3dOdometryConfig | None = None) -> FrontEnd:
    """The front end named by ``config.method``: `RgbdOdometry` or, for an Open3D peer, `Open3dOdometry`."""
    if config.method in OPEN3D_METHODS:
        return Open3dOdometry(config, o3d_config)
    return RgbdOdometry(config)
