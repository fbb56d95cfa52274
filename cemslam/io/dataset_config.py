"""How a sequence is read (`DatasetConfig`, the ``[dataset]`` section): layout, camera, unit, frame selection, bad
frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from cemslam.io.camera_presets import preset_names
from cemslam.io.undistort import CALIBRATION_VALUES, distortion_count_ok
from cemslam.validation import Choice, FieldError, Range, validate

__all__ = ["REPEATED_IMAGE_MODES", "DatasetConfig"]


REPEATED_IMAGE_MODES = ("interpolate", "track")
"""Values of `DatasetConfig.repeated_images`."""


@dataclass
class DatasetConfig:
    """How a sequence is read."""

    depth_scale: Annotated[float, Range(gt=0, finite=True)] = 5000.0
    """Depth PNG units per metre (TUM: 5000)."""
    max_time_diff_s: Annotated[float, Range(gt=0)] = 0.02
    """Largest rgb/depth timestamp difference accepted by the association, seconds."""
    intrinsics: list[float] | None = None
    """``[fx, fy, cx, cy]`` in pixels, optionally followed by 4, 5, 8, 12 or 14 OpenCV distortion coefficients
    ``k1 k2 p1 p2 [k3 ...]`` (the frames are then undistorted); overrides ``calibration.txt`` when set.
    (``__post_init__`` checks the count: `Length` cannot say which counts.)"""
    format: Annotated[str, Choice("auto", "tum", "7scenes", "scannet", "replica", "bag")] = "auto"
    """The input's layout (`cemslam.io.layouts`): ``auto`` (what the path is: ``rgb.txt`` is TUM,
    ``frame-XXXXXX.color.png`` files 7-Scenes, ``color/`` and ``depth/`` a ScanNet export, ``results/frame*.jpg``
    Replica, a ``.bag`` file or a ROS 2 bag folder a bag), or one of those names."""
    topics: list[str] = field(default_factory=list)
    """A bag's colour and depth image topics (two names; empty: found by message type and name)."""
    camera: str = ""
    """A known camera's calibration by name (`cemslam.io.camera_presets`: ``tum1``, ``tum2``, ``tum3``,
    ``7scenes``), instead of ``calibration.txt``; ``intrinsics`` overrides it. Empty: ``calibration.txt``, else the
    TUM camera the folder's name or ``rgb.txt`` header names."""
    start: Annotated[int, Range(ge=0)] = 0
    """First associated frame to use."""
    max_frames: Annotated[int, Range(ge=0)] = 0
    """Number of frames to use (0: all)."""
    stride: Annotated[int, Range(ge=1)] = 1
    """Use every n-th associated frame."""
    rgb_only: bool = False
    """Colour only: ``depth.txt`` and ``depth/`` are never read (they may be absent); frames carry
    ``depth_m = None`` and every ``rgb.txt`` entry is a frame (``cemslam run --rgb-only`` predicts the depth)."""
    skip_bad_frames: bool = True
    """Skip a frame whose images are missing, truncated, unreadable or of the wrong size (with a warning;
    listed under ``skipped_frames`` in the report) instead of stopping the run. Skipped frames get no pose:
    the next good frame is tracked from the previous good one."""
    max_consecutive_bad_frames: Annotated[int, Range(ge=1)] = 10
    """Stop the run (the trajectory so far is saved as partial) when this many frames in a row are bad."""
    repeated_images: Annotated[str, Choice(*REPEATED_IMAGE_MODES)] = "interpolate"
    """What to do with a frame whose colour or depth file is byte-for-byte the previous frame's (a sensor
    driver re-sending its last image for a dropped one; 7-Scenes has ~60 in 600 frames, and its colour and
    depth repeats often fall on different frames). ``"interpolate"``: the frame is not tracked (one of its
    images is stale, so the colour and depth no longer match); it gets the pose at the capture time of its
    depth image (of its colour image with ``rgb_only``), interpolated between the tracked frames around it,
    which is the pose its depth must be fused with. Listed under ``repeated_frames`` in the report.
    ``"track"``: track it like any other frame."""

    def __post_init__(self) -> None:
        if self.topics and len(self.topics) != 2:
            raise FieldError(type(self), "dataset", "topics", "must name two topics, colour then depth", self.topics)
        if self.camera and self.camera not in preset_names():
            raise FieldError(type(self), "dataset", "camera", f"must be one of {', '.join(preset_names())}",
                             self.camera)
        validate(self, "dataset")
        if self.intrinsics is not None:
            if not distortion_count_ok(len(self.intrinsics) - 4):
                raise FieldError(type(self), "dataset", "intrinsics", f"must have {CALIBRATION_VALUES}",
                                 self.intrinsics)
