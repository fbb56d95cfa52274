"""`SynthConfig`: the parameters of a synthetic sequence, and the depth PNG scale."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEPTH_SCALE = 5000.0
"""Depth PNG units per metre (TUM convention)."""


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
        max_depth_m: depth beyond this is written as 0 (invalid), metres; at most 13.1 (uint16 range).
        supersample: colour samples per pixel along each axis (1 = one ray per pixel); depth always
            comes from the pixel-centre ray.
        start_time_s: timestamp of the first frame, seconds.
        blackout: ``(start, end)``: frames ``start <= i < end`` are written all black with zero depth (a
            covered lens), for tracking-loss tests; ground truth keeps the true poses. ``None``: no blackout.
        whip_pan: ``(start, end)``: during frames ``start <= i < end`` the camera pans about its own
            vertical axis away by up to ``whip_pan_deg`` and back (``sin^2`` profile; tens of degrees per
            frame), then continues on its smooth path. ``None``: no whip pan.
        whip_pan_deg: peak angle of the whip pan, degrees.
    """

    width: int = 320
    height: int = 240
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    n_frames: int = 60
    fps: float = 30.0
    seed: int = 0
    rgb_format: str = "jpg"
    jpeg_quality: int = 95
    mean_speed_mps: float = 0.45
    mean_rot_speed_dps: float = 20.0
    motion_freq_hz: tuple[float, float] = (0.08, 0.3)
    n_sinusoids: int = 3
    n_static_objects: int = 6
    moving_objects: int = 0
    moving_object_speed_mps: float = 0.3
    moving_object_size_m: tuple[float, float] = (0.1, 0.22)
    moving_object_freq_hz: tuple[float, float] = (0.15, 0.4)
    depth_noise_m: float = 0.0
    max_depth_m: float = 6.5
    supersample: int = 1
    start_time_s: float = 1000000000.0
    blackout: tuple[int, int] | None = None
    whip_pan: tuple[int, int] | None = None
    whip_pan_deg: float = 90.0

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
        """Check every field.

        Raises:
            ValueError: a field is out of range or of the wrong kind.
        """
        if int(self.width) != self.width or self.width < 8 or int(self.height) != self.height or self.height < 8:
            raise ValueError(f"width/height must be integers >= 8, got {self.width}x{self.height}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if v is None or not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v}")
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if v is None or not np.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v}")
        if int(self.n_frames) != self.n_frames or self.n_frames < 1:
            raise ValueError(f"n_frames must be an integer >= 1, got {self.n_frames}")
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed}")
        if self.rgb_format not in ("jpg", "png"):
            raise ValueError(f"rgb_format must be 'jpg' or 'png', got {self.rgb_format!r}")
        if int(self.jpeg_quality) != self.jpeg_quality or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be an integer in 1..100, got {self.jpeg_quality}")
        if not np.isfinite(self.mean_speed_mps) or self.mean_speed_mps < 0:
            raise ValueError(f"mean_speed_mps must be >= 0, got {self.mean_speed_mps}")
        if not np.isfinite(self.mean_rot_speed_dps) or self.mean_rot_speed_dps < 0:
            raise ValueError(f"mean_rot_speed_dps must be >= 0, got {self.mean_rot_speed_dps}")
        lo, hi = self.motion_freq_hz
        if not (0 < lo <= hi < 0.5 * self.fps):
            raise ValueError(f"motion_freq_hz must satisfy 0 < low <= high < fps/2, got {self.motion_freq_hz}")
        if int(self.n_sinusoids) != self.n_sinusoids or self.n_sinusoids < 1:
            raise ValueError(f"n_sinusoids must be an integer >= 1, got {self.n_sinusoids}")
        for name in ("n_static_objects", "moving_objects"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {v}")
        if not np.isfinite(self.moving_object_speed_mps) or self.moving_object_speed_mps < 0:
            raise ValueError(f"moving_object_speed_mps must be >= 0, got {self.moving_object_speed_mps}")
        slo, shi = self.moving_object_size_m
        if not (0 < slo <= shi <= 1.0):
            raise ValueError(f"moving_object_size_m must satisfy 0 < low <= high <= 1, got {self.moving_object_size_m}")
        flo, fhi = self.moving_object_freq_hz
        if not (0 < flo <= fhi < 0.5 * self.fps):
            raise ValueError(f"moving_object_freq_hz must satisfy 0 < low <= high < fps/2, got {self.moving_object_freq_hz}")
        if not np.isfinite(self.depth_noise_m) or self.depth_noise_m < 0:
            raise ValueError(f"depth_noise_m must be >= 0, got {self.depth_noise_m}")
        if not (0 < self.max_depth_m <= 65535 / DEPTH_SCALE):
            raise ValueError(f"max_depth_m must be in (0, {65535 / DEPTH_SCALE}], got {self.max_depth_m}")
        if int(self.supersample) != self.supersample or not 1 <= self.supersample <= 4:
            raise ValueError(f"supersample must be an integer in 1..4, got {self.supersample}")
        if not np.isfinite(self.start_time_s) or self.start_time_s < 0:
            raise ValueError(f"start_time_s must be >= 0, got {self.start_time_s}")
        for name in ("blackout", "whip_pan"):
            v = getattr(self, name)
            if v is not None and (len(v) != 2 or any(int(x) != x for x in v) or not 0 <= v[0] < v[1]):
                raise ValueError(f"{name} must be None or (start, end) frames with 0 <= start < end, got {v}")
        if not np.isfinite(self.whip_pan_deg) or not 0 < self.whip_pan_deg <= 180:
            raise ValueError(f"whip_pan_deg must be in (0, 180], got {self.whip_pan_deg}")

    def intrinsics(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)``, pixels."""
        return float(self.fx), float(self.fy), float(self.cx), float(self.cy)  # type: ignore[arg-type]
