"""Which front end a run tracks with, how the report names it, and the process-wide thread settings.

The front ends themselves are listed in `cemslam.frontend.registry` and built by
`cemslam.frontend.protocol.make_frontend`; this module adapts them to a run `Config`.
"""

from __future__ import annotations

import sys

from cemslam.config import Config
from cemslam.frontend.protocol import FrontEnd, make_frontend, working_factor_of
from cemslam.frontend.registry import OPEN3D_METHODS, describe

__all__ = ["FrontEnd", "apply_runtime", "colour_factor", "frontend_name", "make_odometry", "uses_torch"]


def make_odometry(config: Config) -> FrontEnd:
    """The front end of ``config.frontend.method``: ours (classical, cemnet, ...) or an Open3D peer."""
    return make_frontend(config.frontend, config.open3d)


def colour_factor(config: Config, width: int) -> int:
    """The factor by which a run of ``config`` may read colour images ``width`` pixels wide smaller (`TumSequence.frames`
    ``colour_factor``): the front end's working-size factor, or 1 where the full-resolution colour is used (the depth
    network of an RGB-only run)."""
    return 1 if config.dataset.rgb_only else working_factor_of(config.frontend, config.open3d, width)


def frontend_name(config: Config) -> str:
    """The report's one-line description of the front end of ``config`` (`cemslam.frontend.registry.describe`)."""
    return describe(config.frontend)


def uses_torch(config: Config) -> bool:
    """Whether a run of ``config`` computes with torch: a learned flow source, or RGB-only (the depth network)."""
    return config.frontend.method not in ("classical", *OPEN3D_METHODS) or config.dataset.rgb_only


def apply_runtime(config: Config) -> None:
    """Apply `RuntimeConfig` (thread counts) to OpenCV, and to torch where the run uses it or it is loaded already.

    (Torch is not imported for a run without a network. Measured effect: docs/tuning/startup.md.)
    """
    import cv2

    if uses_torch(config) or "torch" in sys.modules:
        import torch

        torch.set_num_threads(config.runtime.torch_threads)
    cv2.setNumThreads(config.runtime.opencv_threads)
