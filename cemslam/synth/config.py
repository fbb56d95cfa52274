"""`SynthConfig`: the parameters of a synthetic sequence, and the depth PNG scale."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar

from cemslam import validation
from cemslam.validation import Choice, Range

DEPTH_SCALE = 5000.0
"""Depth PNG units per metre (TUM convention)."""

_Speed = Annotated[float, Range(ge=0, finite=True)]
"""A speed or noise level: a finite number >= 0."""
_FrequencyRange = Annotated[tuple[float, float], Range(gt=0)]
"""``(low, high)`` Hz, both > 0 (and ``low <= high < fps / 2``, checked by `SynthConfig.validate`)."""
_FrameRange = Annotated[tuple[int, int] | None, Range(ge=0)]
"""``(start, end)`` frames, both >= 0 (and ``start < end``, checked by `SynthConfig.validate`), or None."""


@dataclass
class SynthConfig:
    """Parameters of a synthetic sequence; every field is recorded in the sequence's ``README.txt``.

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        fx: focal length, pixels; ``None`` means ``585 * width / 640`` (292.5 at 320 px, Kinect-like).
        fy: focal length, pixels; ``None`` means the same as ``fx``.
        cx: principal point column, pixels; ``None`` means ``width / 2``.
        cy: principal point row, pixels; ``None`` means ``height / 2``.
        n_frames: number of frames.
        fps: frame rate, Hz; timestamp of frame i is ``start_time_s + i / fps``.
        seed: seed of the scene layout, textures, trajectory and noise (same seed, same files).
        rgb_format: ``"jpg"`` or ``"png"``.
        jpeg_quality: JPEG quality, 1-100 (used when ``rgb_format == "jpg"``).
        mean_speed_mps: mean camera translation speed, m/s.
        mean_rot_speed_dps: mean camera rotation speed, deg/s (reached by scaling the look-at wander;
            the look-at constraint alone may already rotate faster, then it is a lower bound).
        motion_freq_hz: (low, high) range of the trajectory's sinusoid frequencies, Hz.
        n_sinusoids: sinusoids summed per axis of the position / look-at wander.
        n_static_objects: boxes and spheres placed in the room (about half boxes on the floor).
        moving_objects: independently moving textured boxes; writes ``mask/``, ``mask.txt``, ``objects.txt``.
        moving_object_speed_mps: mean speed of the moving boxes, m/s.
        moving_object_size_m: (low, high) range of the moving boxes' half-extents, metres (each axis drawn
            uniformly; larger boxes cover more of the image, e.g. for dynamic-scene training).
        moving_object_freq_hz: (low, high) range of the moving boxes' sinusoid frequencies, Hz (higher: the
            same speed within a smaller path, so fast boxes still fit in the room).
        depth_noise_m: Kinect-like noise: Gaussian with std ``depth_noise_m * z**2`` (std at 1 m), metres;
            0 writes exact (quantised) depth. Ground truth is never noisy.
        depth_max_m: depth beyond this is written as 0 (invalid), metres; at most 13.1 (uint16 range).
        supersample: colour samples per pixel along each axis (1 = one ray per pixel); depth always
            comes from the pixel-centre ray.
        start_time_s: timestamp of the first frame, seconds.
        blackout: ``(start, end)``: frames ``start <= i < end`` are written all black with zero depth (a
            covered lens), for tracking-loss tests; ground truth keeps the true poses. ``None``: no blackout.
        whip_pan: ``(start, end)``: during frames ``start <= i < end`` the camera pans about its own
            vertical axis away by up to ``whip_pan_deg`` and back (``sin^2`` profile; tens of degrees per
            frame), then continues on its smooth path. ``None``: no whip pan.
        whip_pan_deg: peak angle of the whip pan, degrees.
        exposure: fraction of the frame interval the shutter is open (0-1): above 0 each colour image is the mean
            of ``BLUR_SAMPLES`` renders at poses spread evenly over that time, centred on the frame's (motion blur
            as a hand-held camera's); depth and ground truth stay those of the frame's own time. 0: sharp images.
    """

    RENAMED_KEYS: ClassVar[dict[str, str]] = {"max_depth_m": "depth_max_m"}
    """Old key -> new key (`cemslam.renamed_keys`): one spelling of the depth limits."""

    width: Annotated[int, Range(ge=8)] = 320
    height: Annotated[int, Range(ge=8)] = 240
    fx: Annotated[float | None, Range(gt=0, finite=True)] = None
    fy: Annotated[float | None, Range(gt=0, finite=True)] = None
    cx: Annotated[float | None, Range(finite=True)] = None
    cy: Annotated[float | None, Range(finite=True)] = None
    n_frames: Annotated[int, Range(ge=1)] = 60
    fps: Annotated[float, Range(gt=0, finite=True)] = 30.0
    seed: Annotated[int, Range(ge=0)] = 0
    rgb_format: Annotated[str, Choice("jpg", "png")] = "jpg"
    jpeg_quality: Annotated[int, Range(ge=1, le=100)] = 95
    mean_speed_mps: _Speed = 0.45
    mean_rot_speed_dps: _Speed = 20.0
    motion_freq_hz: _FrequencyRange = (0.08, 0.3)
    n_sinusoids: Annotated[int, Range(ge=1)] = 3
    n_static_objects: Annotated[int, Range(ge=0)] = 6
    moving_objects: Annotated[int, Range(ge=0)] = 0
    moving_object_speed_mps: _Speed = 0.3
    moving_object_size_m: Annotated[tuple[float, float], Range(gt=0, le=1)] = (0.1, 0.22)
    moving_object_freq_hz: _FrequencyRange = (0.15, 0.4)
    depth_noise_m: _Speed = 0.0
    depth_max_m: Annotated[float, Range(gt=0, le=65535 / DEPTH_SCALE)] = 6.5
    supersample: Annotated[int, Range(ge=1, le=4)] = 1
    start_time_s: Annotated[float, Range(ge=0, finite=True)] = 1000000000.0
    blackout: _FrameRange = None
    whip_pan: _FrameRange = None
    whip_pan_deg: Annotated[float, Range(gt=0, le=180)] = 90.0
    exposure: Annotated[float, Range(ge=0, le=1)] = 0.0

    def __post_init__(self) -> None:
        if self.fx is None:
            self.fx = 585.0 * self.width / 640.0
        if self.fy is None:
            self.fy = self.fx
        if self.cx is None:
            self.cx = self.width / 2.0
        if self.cy is None:
            self.cy = self.height / 2.0
        self.motion_freq_hz = (float(self.motion_freq_hz[0]), float(self.motion_freq_hz[1]))
        for name in ("blackout", "whip_pan"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, tuple(int(x) if float(x).is_integer() else x for x in v))
        self.moving_object_size_m = (float(self.moving_object_size_m[0]), float(self.moving_object_size_m[1]))
        self.moving_object_freq_hz = (float(self.moving_object_freq_hz[0]), float(self.moving_object_freq_hz[1]))
        self.validate()

    def validate(self) -> None:
        """Check every field: its declared type and range, then the rules between fields.

        Raises:
            ValueError: a field is out of range or of the wrong kind.
        """
        validation.validate(self)
        for name in ("fx", "fy", "cx", "cy"):
            if getattr(self, name) is None:  # None is filled in when the config is made, not afterwards
                raise ValueError(f"{name} must be a number, got None")
        for name in ("motion_freq_hz", "moving_object_freq_hz"):
            lo, hi = getattr(self, name)
            if not lo <= hi < 0.5 * self.fps:
                raise ValueError(f"{name} must satisfy 0 < low <= high < fps/2, got {getattr(self, name)}")
        slo, shi = self.moving_object_size_m
        if not slo <= shi:
            raise ValueError(f"moving_object_size_m must satisfy 0 < low <= high <= 1, got {self.moving_object_size_m}")
        for name in ("blackout", "whip_pan"):
            v = getattr(self, name)
            if v is not None and not v[0] < v[1]:
                raise ValueError(f"{name} must be None or (start, end) frames with 0 <= start < end, got {v}")

    def intrinsics(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)``, pixels."""
        return float(self.fx), float(self.fy), float(self.cx), float(self.cy)  # type: ignore[arg-type]
