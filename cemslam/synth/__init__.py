"""Synthetic RGB-D sequences in TUM layout with exact ground truth (Open3D tensor raycasting).

The scene is a closed room (x in [-2, 2] m, y in [-1.5, 1.5] m, z in [0, 3] m, world z up) holding
boxes and spheres. Colours come from a *solid* 3D texture evaluated at the ray hit point (world
coordinates for static geometry, object coordinates for moving boxes), so a surface point looks the same
from every view; shading is Lambertian under fixed directional lights (brightness constancy holds up to
8-bit/JPEG quantisation). The texture is low-pass filtered by the pixel footprint (a "mip-map" in 3D) so
fine detail does not alias.

Camera convention: pinhole, x right, y down, z forward; pixel ``(u, v)`` (column, row, integer centres)
looks along ``[(u - cx) / fx, (v - cy) / fy, 1]``. Depth is z-depth (along the optical axis), written as
``uint16 = round(z * 5000)``, 0 where there is no hit or ``z > max_depth_m``.

Output (TUM layout, see ``shared/data/README.md``): ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``
(``T_world_cam``), ``calibration.txt`` (``fx fy cx cy``), ``rgb/``, ``depth/``, ``README.txt``; with
``moving_objects > 0`` also ``mask.txt`` + ``mask/`` (8-bit PNG, 0 = static, k = moving object k,
1-based) and ``objects.txt`` (``timestamp object_id tx ty tz qx qy qz qw``, ``T_world_obj``).

Example:
    >>> from pathlib import Path
    >>> from cemslam.synth import SynthConfig, generate_sequence
    >>> generate_sequence(Path("samples/synth_room"), SynthConfig(), overwrite=True)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
import open3d as o3d

from cemslam.errors import SynthError
from cemslam.geometry.lie import R_to_quat_xyzw

logger = logging.getLogger(__name__)
_T = TypeVar("_T")

DEPTH_SCALE = 5000.0
"""Depth PNG units per metre (TUM convention)."""

ROOM_MIN = np.array([-2.0, -1.5, 0.0])
"""Room corner with the smallest coordinates, metres (world frame, z up)."""
ROOM_MAX = np.array([2.0, 1.5, 3.0])
"""Room corner with the largest coordinates, metres."""

_CAM_CENTRE = np.array([-1.0, -0.45, 1.45])  # mean camera position, metres
_LOOK_CENTRE = np.array([0.8, 0.45, 1.05])  # mean look-at point, metres
_AXIS_WEIGHTS = np.array([1.0, 0.8, 0.45])  # relative excursion per world axis (less vertical motion)
_HORIZON_S = 60.0  # speeds are normalised over this fixed horizon, so shorter sequences are prefixes
_CAM_WALL_MARGIN_M = 0.35
_OBJ_CLEARANCE_M = 0.55  # bounding sphere to the camera's reachable box
_LIGHTS = (
    (np.array([0.45, -0.35, 0.82]), 0.55),
    (np.array([-0.6, 0.7, 0.38]), 0.25),
)
_AMBIENT = 0.35
_HASH_BITS = 12
_OCTAVE_CELLS_M = (0.5, 0.2, 0.08, 0.032, 0.013)  # value-noise cell sizes, metres
_OCTAVE_AMPS = (0.38, 0.26, 0.18, 0.13, 0.1)
_COLOUR_OCTAVES = 2  # the hue-mix field uses only the coarse octaves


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


# --------------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------------


@dataclass
class _Material:
    """Solid-texture parameters of one object (all in metres / linear RGB in [0, 1])."""

    base: np.ndarray  # (3,)
    alt: np.ndarray  # (3,)
    stripe_dir: np.ndarray  # (3,) unit
    stripe_period: float  # metres; 0 = no stripes
    stripe_duty: float
    checker_m: float  # floor-style checkerboard tile size, metres; 0 = none
    offset: np.ndarray  # (3,) noise-domain offset, metres


@dataclass
class _Object:
    kind: str  # "box" | "quad" | "sphere"
    mesh_vertices: np.ndarray  # (V, 3) in the object frame, metres
    mesh_triangles: np.ndarray  # (F, 3) int
    material: _Material
    T_world_obj: np.ndarray  # (4, 4) pose for static objects / pose at t = 0 for moving ones
    radius: float = 0.0  # spheres: radius; others: bounding radius, metres
    moving: bool = False
    # Moving objects: centre(t) = centre0 + sum_k amp_k * sin(2 pi f_k t + phi_k); yaw(t) = yaw_rate * t.
    motion_amp: np.ndarray | None = None  # (K, 3)
    motion_freq: np.ndarray | None = None  # (K,)
    motion_phase: np.ndarray | None = None  # (K, 3)
    yaw_rate: float = 0.0  # rad/s

    def pose_at(self, t_s: float) -> np.ndarray:
        """``T_world_obj`` (4, 4) at time ``t_s`` seconds since the first frame."""
        if not self.moving:
            return self.T_world_obj
        assert self.motion_amp is not None and self.motion_freq is not None and self.motion_phase is not None
        arg = 2.0 * np.pi * self.motion_freq[:, None] * t_s + self.motion_phase
        T = self.T_world_obj.copy()
        T[:3, 3] = self.T_world_obj[:3, 3] + (self.motion_amp * np.sin(arg)).sum(axis=0)
        T[:3, :3] = _rot_z(self.yaw_rate * t_s) @ self.T_world_obj[:3, :3]
        return T


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box_mesh(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed box centred at the origin, half extents ``half`` (3,), metres; outward winding."""
    v = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    v *= half
    # Vertex index = 4*ix + 2*iy + iz.
    f = np.array(
        [
            [0, 1, 3], [0, 3, 2],  # x-
            [4, 6, 7], [4, 7, 5],  # x+
            [0, 4, 5], [0, 5, 1],  # y-
            [2, 3, 7], [2, 7, 6],  # y+
            [0, 2, 6], [0, 6, 4],  # z-
            [1, 5, 7], [1, 7, 3],  # z+
        ],
        dtype=np.int32,
    )  # fmt: skip
    return v, f


def _quad_mesh(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles over 4 corners (4, 3) given in order around the quad."""
    return corners.astype(np.float64), np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def _sphere_mesh(radius: float) -> tuple[np.ndarray, np.ndarray]:
    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=32)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int32)


def _random_colour(rng: np.random.Generator, sat: tuple[float, float], val: tuple[float, float]) -> np.ndarray:
    """A random RGB colour (3,) in [0, 1] from an HSV draw."""
    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(*sat)
    v = rng.uniform(*val)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _random_material(rng: np.random.Generator, stripes: bool, checker_m: float = 0.0) -> _Material:
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return _Material(
        base=_random_colour(rng, (0.3, 0.8), (0.55, 0.95)),
        alt=_random_colour(rng, (0.2, 0.9), (0.35, 0.95)),
        stripe_dir=d,
        stripe_period=float(rng.uniform(0.06, 0.3)) if stripes else 0.0,
        stripe_duty=float(rng.uniform(0.12, 0.35)),
        checker_m=checker_m,
        offset=rng.uniform(-20.0, 20.0, size=3),
    )


# --------------------------------------------------------------------------------------------------
# Trajectory
# --------------------------------------------------------------------------------------------------


@dataclass
class _Wander:
    """Sum of sinusoids per axis: ``x(t) = scale * sum_k amp[k] * sin(2 pi freq[k] t + phase[k])``."""

    amp: np.ndarray  # (K, D)
    freq: np.ndarray  # (K, D) Hz
    phase: np.ndarray  # (K, D) rad
    scale: float = 1.0

    def value(self, t: np.ndarray) -> np.ndarray:
        """(T, D) at times ``t`` (T,) seconds."""
        arg = 2.0 * np.pi * self.freq[None] * t[:, None, None] + self.phase[None]
        return self.scale * (self.amp[None] * np.sin(arg)).sum(axis=1)

    def rate(self, t: np.ndarray) -> np.ndarray:
        """(T, D) time derivative at ``t`` (T,) seconds."""
        arg = 2.0 * np.pi * self.freq[None] * t[:, None, None] + self.phase[None]
        return self.scale * (self.amp[None] * 2.0 * np.pi * self.freq[None] * np.cos(arg)).sum(axis=1)

    def bound(self) -> np.ndarray:
        """(D,) bound on ``|value|`` over all times."""
        return self.scale * np.abs(self.amp).sum(axis=0)


def _random_wander(rng: np.random.Generator, k: int, dims: int, freq_hz: tuple[float, float]) -> _Wander:
    return _Wander(
        amp=rng.uniform(0.5, 1.0, size=(k, dims)) * rng.choice([-1.0, 1.0], size=(k, dims)),
        freq=rng.uniform(freq_hz[0], freq_hz[1], size=(k, dims)),
        phase=rng.uniform(0.0, 2.0 * np.pi, size=(k, dims)),
    )


def _look_at(p: np.ndarray, g: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations (T, 3, 3) at positions ``p`` (T, 3) looking at ``g`` (T, 3), z up."""
    f = g - p
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    right = np.cross(f, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(f, right)
    R = np.stack([right, down, f], axis=2)  # columns: camera x, y, z in world
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.zeros((len(roll), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    return R @ Rz


def _mean_angular_speed_dps(R: np.ndarray, dt: float) -> float:
    rel = np.einsum("tji,tjk->tik", R[:-1], R[1:])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).mean() / dt)


class _Trajectory:
    """Smooth camera trajectory; speeds normalised over a fixed horizon (independent of n_frames)."""

    def __init__(self, config: SynthConfig, rng: np.random.Generator) -> None:
        k = int(config.n_sinusoids)
        self.pos = _random_wander(rng, k, 3, config.motion_freq_hz)
        self.pos.amp *= _AXIS_WEIGHTS
        self.look = _random_wander(rng, k, 3, config.motion_freq_hz)
        self.roll = _random_wander(rng, k, 1, config.motion_freq_hz)
        self.roll.amp *= 0.12  # radians of roll per metre of look-at wander scale
        t = np.arange(0.0, _HORIZON_S, 1.0 / 30.0)
        speed = float(np.linalg.norm(self.pos.rate(t), axis=1).mean())
        self.pos.scale = config.mean_speed_mps / speed if speed > 0 else 0.0
        self._fit_rotation(t, config.mean_rot_speed_dps)

    def _rotations(self, t: np.ndarray) -> np.ndarray:
        self.roll.scale = self.look.scale
        return _look_at(_CAM_CENTRE + self.pos.value(t), _LOOK_CENTRE + self.look.value(t), self.roll.value(t)[:, 0])

    def _fit_rotation(self, t: np.ndarray, target_dps: float) -> None:
        dt = float(t[1] - t[0])
        self.look.scale = 0.0
        base = _mean_angular_speed_dps(self._rotations(t), dt)
        if base >= target_dps:
            logger.warning(
                "camera rotation from the look-at constraint alone is %.1f deg/s >= requested %.1f deg/s",
                base,
                target_dps,
            )
            return
        lo, hi = 0.0, 0.2
        self.look.scale = hi
        while _mean_angular_speed_dps(self._rotations(t), dt) < target_dps:
            lo, hi = hi, hi * 2.0
            if hi > 4.0:
                raise SynthError(f"cannot reach a mean rotation speed of {target_dps} deg/s")
            self.look.scale = hi
        for _ in range(40):
            self.look.scale = 0.5 * (lo + hi)
            if _mean_angular_speed_dps(self._rotations(t), dt) < target_dps:
                lo = self.look.scale
            else:
                hi = self.look.scale
        self.look.scale = 0.5 * (lo + hi)

    def poses(self, t: np.ndarray) -> np.ndarray:
        """``T_world_cam`` (T, 4, 4) at times ``t`` (T,) seconds since the first frame."""
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, :3] = self._rotations(t)
        T[:, :3, 3] = _CAM_CENTRE + self.pos.value(t)
        return T

    def reach(self) -> tuple[np.ndarray, np.ndarray]:
        """Box (lo (3,), hi (3,)) that holds every camera position the trajectory can reach, metres."""
        b = self.pos.bound()
        return _CAM_CENTRE - b, _CAM_CENTRE + b


# --------------------------------------------------------------------------------------------------
# Scene layout
# --------------------------------------------------------------------------------------------------


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))


def _build_scene(config: SynthConfig, rng: np.random.Generator, traj: _Trajectory) -> list[_Object]:
    objects: list[_Object] = []
    # Room: six inward-facing quads (separate geometries so each gets its own material).
    x0, y0, z0 = ROOM_MIN
    x1, y1, z1 = ROOM_MAX
    faces = [
        np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]]),  # floor
        np.array([[x0, y0, z1], [x0, y1, z1], [x1, y1, z1], [x1, y0, z1]]),  # ceiling
        np.array([[x0, y0, z0], [x0, y1, z0], [x0, y1, z1], [x0, y0, z1]]),  # x- wall
        np.array([[x1, y0, z0], [x1, y0, z1], [x1, y1, z1], [x1, y1, z0]]),  # x+ wall
        np.array([[x0, y0, z0], [x0, y0, z1], [x1, y0, z1], [x1, y0, z0]]),  # y- wall
        np.array([[x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1]]),  # y+ wall
    ]
    for i, corners in enumerate(faces):
        v, f = _quad_mesh(corners)
        mat = _random_material(rng, stripes=i >= 2, checker_m=0.5 if i == 0 else 0.0)
        if i == 1:
            mat.base = np.array([0.85, 0.84, 0.8])  # pale ceiling
        objects.append(_Object("quad", v, f, mat, np.eye(4), radius=0.0))

    cam_lo, cam_hi = traj.reach()
    placed: list[tuple[np.ndarray, float]] = []

    def place(
        radius: float,
        z_range: tuple[float, float],
        extra: float,
        check_z: bool = True,
        rng: np.random.Generator = rng,
    ) -> np.ndarray | None:
        axes = 3 if check_z else 2
        for _ in range(2000):
            c = np.array([rng.uniform(-0.5, 1.9), rng.uniform(-1.4, 1.4), rng.uniform(*z_range)])
            if np.any((c - radius - extra)[:axes] < ROOM_MIN[:axes] + 0.02) or np.any(
                (c + radius + extra)[:axes] > ROOM_MAX[:axes] - 0.02
            ):
                continue
            if _box_distance(c, cam_lo, cam_hi) < radius + extra + _OBJ_CLEARANCE_M:
                continue
            if any(np.linalg.norm(c - q) < radius + extra + r for q, r in placed):
                continue
            placed.append((c, radius + extra))
            return c
        return None

    # Moving boxes first (they need the most free space), from their own random stream.
    mrng = np.random.default_rng(rng.integers(0, 2**63))
    for _ in range(int(config.moving_objects)):
        half = mrng.uniform(*config.moving_object_size_m, size=3)
        r = float(np.linalg.norm(half))
        w = _random_wander(mrng, 2, 3, config.moving_object_freq_hz)
        w.amp *= np.array([1.0, 1.0, 0.5])
        t = np.arange(0.0, _HORIZON_S, 1.0 / 30.0)
        speed = float(np.linalg.norm(w.rate(t), axis=1).mean())
        w.scale = config.moving_object_speed_mps / speed if speed > 0 else 0.0
        extra = float(np.linalg.norm(w.bound()))
        c = place(r, (0.3, 2.7), extra, rng=mrng)
        if c is None:
            raise SynthError("could not fit the moving objects' paths in the room; use fewer moving_objects")
        v, f = _box_mesh(half)
        T = np.eye(4)
        T[:3, :3] = _rot_z(mrng.uniform(0.0, np.pi))
        T[:3, 3] = c
        obj = _Object("box", v, f, _random_material(mrng, stripes=True), T, radius=r, moving=True)
        obj.motion_amp = w.scale * w.amp
        obj.motion_freq = w.freq[:, 0].copy()
        obj.motion_phase = w.phase
        obj.yaw_rate = float(mrng.uniform(0.3, 0.8) * mrng.choice([-1.0, 1.0]))
        objects.append(obj)
    skipped = 0
    for i in range(int(config.n_static_objects)):
        if i % 2 == 0:  # box standing on the floor
            half = np.array([rng.uniform(0.12, 0.35), rng.uniform(0.12, 0.35), rng.uniform(0.12, 0.4)])
            r = float(np.linalg.norm(half))
            c = place(r, (half[2], half[2]), 0.0, check_z=False)
            if c is None:
                skipped += 1
                continue
            v, f = _box_mesh(half)
            T = np.eye(4)
            T[:3, :3] = _rot_z(rng.uniform(0.0, np.pi))
            T[:3, 3] = c
            objects.append(_Object("box", v, f, _random_material(rng, stripes=True), T, radius=r))
        else:  # floating sphere
            radius = float(rng.uniform(0.15, 0.35))
            c = place(radius, (0.4, 2.4), 0.0)
            if c is None:
                skipped += 1
                continue
            v, f = _sphere_mesh(radius)
            T = np.eye(4)
            T[:3, 3] = c
            objects.append(_Object("sphere", v, f, _random_material(rng, stripes=i % 4 == 1), T, radius=radius))

    if skipped:
        logger.warning("%d of %d static objects did not fit the room and were left out", skipped, config.n_static_objects)
    return objects


# --------------------------------------------------------------------------------------------------
# Solid texture
# --------------------------------------------------------------------------------------------------


class _SolidTexture:
    """Multi-octave 3D value noise (hashed lattice), footprint-filtered, plus stripes and checkers."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.tables = [rng.uniform(0.0, 1.0, size=1 << _HASH_BITS).astype(np.float32) for _ in range(2)]
        self.octave_offsets = rng.uniform(0.0, 100.0, size=(len(_OCTAVE_CELLS_M), 3)).astype(np.float32)

    def _noise(self, x: np.ndarray, cols: int) -> list[np.ndarray]:
        """Value noise at lattice coordinates ``x`` (N, 3) float32; returns ``cols`` arrays (N,) in [0, 1]."""
        xf = np.floor(x)
        fr = x - xf
        fr = fr * fr * (np.float32(3.0) - np.float32(2.0) * fr)  # smoothstep fade
        xi = xf.astype(np.int32)
        with np.errstate(over="ignore"):
            hx = xi[:, 0] * np.int32(73856093)
            hy = xi[:, 1] * np.int32(19349663)
            hz = xi[:, 2] * np.int32(83492791)
            hx1 = hx + np.int32(73856093)
            hy1 = hy + np.int32(19349663)
            hz1 = hz + np.int32(83492791)
        mask = np.int32((1 << _HASH_BITS) - 1)
        idx = []
        for a in (hx, hx1):
            for b in (hy, hy1):
                ab = a ^ b
                idx.append(((ab ^ hz) & mask, (ab ^ hz1) & mask))
        fx, fy, fz = fr[:, 0], fr[:, 1], fr[:, 2]
        out = []
        for col in range(cols):
            tab = self.tables[col]
            c = [(np.take(tab, i0), np.take(tab, i1)) for i0, i1 in idx]
            z = [lo + fz * (hi - lo) for lo, hi in c]  # corners (x, y) = 00, 01, 10, 11
            y0 = z[0] + fy * (z[1] - z[0])
            y1 = z[2] + fy * (z[3] - z[2])
            out.append(y0 + fx * (y1 - y0))
        return out

    def shade(
        self,
        p: np.ndarray,
        footprint: np.ndarray,
        base: np.ndarray,
        alt: np.ndarray,
        stripe_dir: np.ndarray,
        stripe_period: np.ndarray,
        stripe_duty: np.ndarray,
        checker_m: np.ndarray,
    ) -> np.ndarray:
        """Albedo (N, 3) in [0, 1] at texture-space points.

        Args:
            p: (N, 3) texture-space points (object or world frame plus the material offset), metres.
            footprint: (N,) size of the pixel's footprint on the surface, metres (low-pass width).
            base, alt: (N, 3) the two colours mixed by the coarse noise.
            stripe_dir: (N, 3) unit stripe normals; stripe_period (N,) metres (0 = none);
                stripe_duty (N,) fraction of a period that is dark.
            checker_m: (N,) checkerboard tile size, metres (0 = none).
        """
        n = p.shape[0]
        lum = np.full(n, 0.5, dtype=np.float32)
        mix = np.full(n, 0.5, dtype=np.float32)
        fp = footprint.astype(np.float32)
        for o, (cell, amp) in enumerate(zip(_OCTAVE_CELLS_M, _OCTAVE_AMPS, strict=True)):
            # Fade an octave out when its cell spans fewer than ~3 pixels (fully gone at 1.5 px).
            weight = np.clip((np.float32(cell) / fp - np.float32(1.5)) / np.float32(1.5), 0.0, 1.0)
            sel = np.flatnonzero(weight > 0)
            if sel.size == 0:
                continue
            cols = 2 if o < _COLOUR_OCTAVES else 1
            full = sel.size == n
            pts = p if full else p[sel]
            vals = self._noise(pts * np.float32(1.0 / cell) + self.octave_offsets[o], cols)
            wsel = np.float32(amp) * (weight if full else weight[sel])
            if full:
                lum += wsel * (vals[0] - np.float32(0.5))
            else:
                lum[sel] += wsel * (vals[0] - np.float32(0.5))
            if cols == 2:
                if full:
                    mix += np.float32(1.6) * wsel * (vals[1] - np.float32(0.5))
                else:
                    mix[sel] += np.float32(1.6) * wsel * (vals[1] - np.float32(0.5))
        lum = lum[:, None]
        mix = mix[:, None]
        m = np.clip(mix, 0.0, 1.0)
        m = m * m * (3.0 - 2.0 * m)
        albedo = (base + m * (alt - base)) * np.clip(0.45 + 1.2 * lum, 0.05, 1.6)
        # Stripes: signed distance to the band edge, anti-aliased over the footprint.
        has = stripe_period > 0
        if np.any(has):
            per = np.where(has, stripe_period, 1.0)
            u = np.einsum("ij,ij->i", p, stripe_dir) / per
            cov = _band_coverage(u, stripe_duty, per, footprint) * has
            albedo *= (1.0 - 0.6 * cov)[:, None]
        has = checker_m > 0
        if np.any(has):
            tile = np.where(has, checker_m, 1.0)
            a = _band_coverage(p[:, 0] / tile, np.full(n, 0.5), tile, footprint)
            b = _band_coverage(p[:, 1] / tile, np.full(n, 0.5), tile, footprint)
            chk = (0.5 - 2.0 * (a - 0.5) * (b - 0.5)) * has
            albedo *= (1.0 - 0.4 * chk)[:, None]
        return albedo


def _band_coverage(u: np.ndarray, duty: np.ndarray, period: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Fraction (N,) of a pixel footprint inside the bands ``frac(u) < duty``; u in periods."""
    t = u - np.floor(u)
    inside = t < duty
    d_in = np.minimum(t, duty - t)
    d_out = np.minimum(t - duty, 1.0 - t)
    signed_m = np.where(inside, d_in, -d_out) * period
    return np.clip(0.5 + signed_m / np.maximum(footprint, 1e-6), 0.0, 1.0)


# --------------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------------


class _Renderer:
    """Raycasts the scene for one camera pose at a time."""

    def __init__(self, config: SynthConfig, objects: list[_Object], texture: _SolidTexture) -> None:
        self.config = config
        self.objects = objects
        self.texture = texture
        fx, fy, cx, cy = config.intrinsics()
        w, h = int(config.width), int(config.height)
        ss = int(config.supersample)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        # Pixel-centre rays (depth), then sub-pixel rays (colour) when supersampling.
        self.rays_centre = (
            np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3).astype(np.float32)
        )
        if ss == 1:
            self.rays_colour = self.rays_centre
        else:
            offs = (np.arange(ss) + 0.5) / ss - 0.5
            sub = [
                np.stack([(u + du - cx) / fx, (v + dv - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
                for dv in offs
                for du in offs
            ]
            self.rays_colour = np.concatenate(sub, axis=0).astype(np.float32)
        self.pixel_angle = 1.0 / np.sqrt(fx * fy)  # footprint per metre of z, metres
        mats = [o.material for o in objects]
        self.base = np.array([m.base for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.alt = np.array([m.alt for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.sdir = np.array([m.stripe_dir for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.sper = np.array([m.stripe_period for m in mats] + [0.0], dtype=np.float32)
        self.sduty = np.array([m.stripe_duty for m in mats] + [0.0], dtype=np.float32)
        self.chk = np.array([m.checker_m for m in mats] + [0.0], dtype=np.float32)
        self.offset = np.array([m.offset for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.sphere_centre = np.array(
            [o.T_world_obj[:3, 3] if o.kind == "sphere" else np.zeros(3) for o in objects] + [np.zeros(3)],
            dtype=np.float32,
        )
        self.is_sphere = np.array([o.kind == "sphere" for o in objects] + [False])
        self.moving_ids = np.array([i for i, o in enumerate(objects) if o.moving], dtype=np.int64)
        self.static_scene: o3d.t.geometry.RaycastingScene | None = None
        if self.moving_ids.size == 0:
            self.static_scene = self._make_scene(0.0)
            # The first query builds the BVH; do it here so worker threads only ever read the scene.
            self.static_scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 1, 1, 0, 0]], dtype=np.float32)))

    def _make_scene(self, t_s: float) -> o3d.t.geometry.RaycastingScene:
        scene = o3d.t.geometry.RaycastingScene()
        for i, obj in enumerate(self.objects):
            T = obj.pose_at(t_s)
            verts = obj.mesh_vertices @ T[:3, :3].T + T[:3, 3]
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(verts.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(obj.mesh_triangles.astype(np.int32))
            gid = scene.add_triangles(mesh)
            if gid != i:
                raise SynthError(f"unexpected Open3D geometry id {gid} for object {i}")
        return scene

    def render(
        self, T_world_cam: np.ndarray, t_s: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
        """Render one frame.

        Args:
            T_world_cam: (4, 4) camera pose.
            t_s: time since the first frame, seconds (poses of moving objects).
            rng: generator for depth noise.

        Returns:
            ``(bgr, depth_u16, mask_u8, poses)``: (H, W, 3) uint8 BGR, (H, W) uint16 depth
            (``z * 5000``), (H, W) uint8 moving-object ids (1-based, 0 = static), and the moving objects'
            ``T_world_obj`` (4, 4) at this time.
        """
        cfg = self.config
        h, w = int(cfg.height), int(cfg.width)
        scene = self.static_scene if self.static_scene is not None else self._make_scene(t_s)
        poses = [self.objects[i].pose_at(t_s) for i in self.moving_ids]
        T_obj_world = {int(i): _inv(p) for i, p in zip(self.moving_ids, poses, strict=True)}
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]

        z, gid_c, nrm, dirs = self._cast(scene, self.rays_centre, R, c)
        z_col, gid = z, gid_c
        if self.rays_colour is not self.rays_centre:
            z_col, gid, nrm, dirs = self._cast(scene, self.rays_colour, R, c)
        colour = self._colour(z_col, gid, nrm, dirs, c, T_obj_world)
        ss2 = int(cfg.supersample) ** 2
        if ss2 > 1:
            colour = colour.reshape(ss2, h * w, 3).mean(axis=0)
        bgr = np.clip(np.rint(colour[:, ::-1] * 255.0), 0, 255).astype(np.uint8).reshape(h, w, 3)

        z = z.astype(np.float64)
        valid = np.isfinite(z) & (z <= cfg.max_depth_m) & (z > 0)
        z_out = np.where(valid, z, 0.0)
        if cfg.depth_noise_m > 0:
            z_out = z_out + rng.normal(size=z_out.shape) * (cfg.depth_noise_m * z_out**2)
            valid &= (z_out > 0) & (z_out <= 65535 / DEPTH_SCALE)
        depth = np.where(valid, np.rint(z_out * DEPTH_SCALE), 0).astype(np.uint16).reshape(h, w)
        mask = np.zeros(h * w, dtype=np.uint8)
        for k, i in enumerate(self.moving_ids):
            mask[gid_c == i] = k + 1
        return bgr, depth, mask.reshape(h, w), poses

    def _cast(
        self, scene: o3d.t.geometry.RaycastingScene, rays_cam: np.ndarray, R: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        # float32 matmul with a contiguous operand (float64 BLAS here can stall behind Open3D's threads).
        dirs = rays_cam @ np.ascontiguousarray(R.T, dtype=np.float32)
        rays = np.empty((rays_cam.shape[0], 6), dtype=np.float32)
        rays[:, :3] = c
        rays[:, 3:] = dirs
        out = scene.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy()  # float32, parametric: hit = c + t * dirs, so t is the z-depth
        gid = out["geometry_ids"].numpy().astype(np.int64)
        gid[~np.isfinite(t)] = len(self.objects)
        nrm = out["primitive_normals"].numpy()
        return t, gid, nrm, rays[:, 3:]

    def _colour(
        self,
        z: np.ndarray,
        gid: np.ndarray,
        nrm: np.ndarray,
        dirs: np.ndarray,
        c: np.ndarray,
        T_obj_world: dict[int, np.ndarray],
    ) -> np.ndarray:
        """Shaded RGB (N, 3) in [0, 1] for rays with z-depth ``z`` (N,) hitting geometry ``gid`` (N,)."""
        f32 = np.float32
        hit = np.isfinite(z)
        zh = np.where(hit, z, f32(1.0))
        p = c.astype(f32) + dirs * zh[:, None]  # world hit points, metres
        is_sph = self.is_sphere[gid]
        nrm = nrm.copy()
        if np.any(is_sph):
            ns = p[is_sph] - self.sphere_centre[gid[is_sph]]
            nrm[is_sph] = ns / np.linalg.norm(ns, axis=1, keepdims=True)
        dlen = np.sqrt(np.einsum("ij,ij->i", dirs, dirs))
        cos_view = np.einsum("ij,ij->i", nrm, dirs) / dlen
        nrm *= -np.sign(cos_view + f32(1e-12))[:, None]  # face the camera
        # Texture-space points: world for static geometry, object frame for moving objects.
        tex_p = p.copy()
        for i, Tow in T_obj_world.items():
            sel = gid == i
            if np.any(sel):
                tex_p[sel] = p[sel] @ Tow[:3, :3].T.astype(f32) + Tow[:3, 3].astype(f32)
        tex_p += self.offset[gid]
        # Footprint: pixel size at this depth, stretched by the obliquity of the surface.
        footprint = zh * dlen * f32(self.pixel_angle) / np.clip(np.abs(cos_view), f32(0.25), f32(1.0))
        albedo = self.texture.shade(
            tex_p,
            footprint,
            self.base[gid],
            self.alt[gid],
            self.sdir[gid],
            self.sper[gid],
            self.sduty[gid],
            self.chk[gid],
        )
        light = np.full(len(z), _AMBIENT, dtype=f32)
        for d, strength in _LIGHTS:
            dn = (d / np.linalg.norm(d)).astype(f32)
            light += f32(strength) * np.clip(nrm @ dn, f32(0.0), None)
        rgb = albedo * light[:, None]
        rgb[~hit] = 0.0
        return rgb


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------


def _pose_line(ts: float, T: np.ndarray, prefix: str = "") -> str:
    q = R_to_quat_xyzw(T[:3, :3])
    t = T[:3, 3]
    vals = " ".join(f"{x:.9f}" for x in (*t, *q))
    return f"{ts:.6f} {prefix}{vals}"


def _apply_whip_pan(poses: np.ndarray, config: SynthConfig) -> np.ndarray:
    """``poses`` (N, 4, 4) ``T_world_cam`` with the whip pan of ``config`` (if any) applied.

    Frame ``i`` of the pan ``[s, e)`` is turned about the camera's y axis (down) by
    ``whip_pan_deg * sin^2(pi * (i - s + 1) / (e - s + 1))``: away and back, zero outside the pan.
    """
    if config.whip_pan is None:
        return poses
    s, e = config.whip_pan
    out = poses.copy()
    for i in range(s, min(e, len(poses))):
        a = np.radians(config.whip_pan_deg) * np.sin(np.pi * (i - s + 1) / (e - s + 1)) ** 2
        c, sn = np.cos(a), np.sin(a)
        R_y = np.array([[c, 0.0, sn], [0.0, 1.0, 0.0], [-sn, 0.0, c]])
        out[i, :3, :3] = poses[i, :3, :3] @ R_y
    return out


def _check_target(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() or out_dir.is_symlink():
        if not out_dir.is_dir():
            raise SynthError(f"{out_dir} exists and is not a folder")
        if any(out_dir.iterdir()) and not overwrite:
            raise SynthError(f"{out_dir} exists and is not empty (pass overwrite=True to replace it)")


def _readme(config: SynthConfig, n_objects: int) -> str:
    cfg = json.dumps(dataclasses.asdict(config), indent=2, sort_keys=True)
    lines = [
        "SYNTHETIC RGB-D sequence generated by cemslam.synth.generate_sequence (not real sensor data).",
        "",
        "Scene: a closed room x in [-2, 2] m, y in [-1.5, 1.5] m, z in [0, 3] m (world z up) with",
        f"{n_objects} objects inside; solid 3D procedural textures, fixed Lambertian lighting.",
        "Ground truth is exact: groundtruth.txt holds the poses the frames were rendered from",
        "(T_world_cam, camera x right, y down, z forward).",
        "Depth: 16-bit PNG, z-depth along the optical axis, metres = value / 5000, 0 = no hit/too far",
        f"(> {config.max_depth_m} m)."
        + (f" Gaussian noise std {config.depth_noise_m} * z^2 m added." if config.depth_noise_m > 0 else ""),
        "Pixel (u, v) (integer centres) looks along [(u - cx) / fx, (v - cy) / fy, 1]; calibration.txt = fx fy cx cy.",
    ]
    if config.blackout is not None:
        lines.append(f"Frames {config.blackout[0]} to {config.blackout[1] - 1} are all black with zero depth "
                     "(blackout, for tracking-loss tests).")
    if config.whip_pan is not None:
        lines.append(f"Frames {config.whip_pan[0]} to {config.whip_pan[1] - 1}: whip pan up to "
                     f"{config.whip_pan_deg} deg about the camera's vertical axis and back.")
    if config.moving_objects > 0:
        lines += [
            f"{config.moving_objects} boxes move independently: mask/ (8-bit PNG, 0 = static, k = moving",
            "object k, 1-based) and objects.txt (timestamp object_id tx ty tz qx qy qz qw, T_world_obj).",
        ]
    lines += [
        "",
        "Regenerate with:",
        "  from cemslam.synth import SynthConfig, generate_sequence",
        "  generate_sequence(out_dir, SynthConfig(**config), overwrite=True)",
        "",
        "config =",
        cfg,
        "",
    ]
    return "\n".join(lines)


def _progress(items: Iterable[_T], total: int, progress: bool) -> Iterable[_T]:
    if not progress:
        return items
    from tqdm import tqdm

    return tqdm(items, total=total, desc="synth", unit="frame")


def generate_sequence(out_dir: Path, config: SynthConfig, progress: bool = False, overwrite: bool = False) -> Path:
    """Render a synthetic RGB-D sequence in TUM layout with exact ground truth.

    The sequence is written to a temporary folder next to ``out_dir`` and renamed into place at the end,
    so a failed run leaves nothing half-written. The output is a deterministic function of ``config``
    (same config, same bytes on the same platform and library versions). Shorter sequences with otherwise
    equal configs are prefixes of longer ones (same scene, same trajectory).

    Args:
        out_dir: folder to create; its parent is created if needed.
        config: sequence parameters.
        progress: show a tqdm progress bar on stderr.
        overwrite: replace ``out_dir`` if it exists and is not empty.

    Returns:
        ``out_dir``.

    Raises:
        ValueError: ``config`` is invalid.
        SynthError: ``out_dir`` is not empty and ``overwrite`` is False, is a file, or the scene cannot be
            laid out for this config (camera leaves the room, objects do not fit).
    """
    if not isinstance(config, SynthConfig):
        raise ValueError(f"config must be a SynthConfig, got {type(config).__name__}")
    config.validate()
    out_dir = Path(out_dir)
    _check_target(out_dir, overwrite)
    t_start = time.perf_counter()

    rng = np.random.default_rng([int(config.seed), 0x5EED])
    traj = _Trajectory(config, np.random.default_rng([int(config.seed), 1]))
    times = np.arange(int(config.n_frames)) / float(config.fps)
    poses = _apply_whip_pan(traj.poses(times), config)
    pos = poses[:, :3, 3]
    if np.any(pos < ROOM_MIN + _CAM_WALL_MARGIN_M) or np.any(pos > ROOM_MAX - _CAM_WALL_MARGIN_M):
        raise SynthError("the camera trajectory leaves the room; lower mean_speed_mps or raise motion_freq_hz")
    objects = _build_scene(config, np.random.default_rng([int(config.seed), 2]), traj)
    texture = _SolidTexture(rng)
    renderer = _Renderer(config, objects, texture)
    stamps = [float(config.start_time_s) + float(t) for t in times]
    names = [f"{ts:.6f}" for ts in stamps]
    if len(set(names)) != len(names):
        raise ValueError("fps too high: timestamps collide at microsecond resolution")

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        (tmp / "rgb").mkdir()
        (tmp / "depth").mkdir()
        dynamic = config.moving_objects > 0
        if dynamic:
            (tmp / "mask").mkdir()
        ext = config.rgb_format
        rgb_params = [cv2.IMWRITE_JPEG_QUALITY, int(config.jpeg_quality)] if ext == "jpg" else []
        png_params = [cv2.IMWRITE_PNG_COMPRESSION, 7]
        kind = "JPEG" if ext == "jpg" else "PNG"

        def render_frame(i: int) -> list[np.ndarray]:
            # Frames are independent (own noise generator), so threads do not change the output.
            noise_rng = np.random.default_rng([int(config.seed), 3, i])
            bgr, depth, mask, obj_poses = renderer.render(poses[i], float(times[i]), noise_rng)
            if config.blackout is not None and config.blackout[0] <= i < config.blackout[1]:
                bgr, depth = np.zeros_like(bgr), np.zeros_like(depth)  # covered lens: nothing seen, no depth
            if not cv2.imwrite(str(tmp / "rgb" / f"{names[i]}.{ext}"), bgr, rgb_params):
                raise SynthError(f"could not write rgb frame {i}")
            if not cv2.imwrite(str(tmp / "depth" / f"{names[i]}.png"), depth, png_params):
                raise SynthError(f"could not write depth frame {i}")
            if dynamic and not cv2.imwrite(str(tmp / "mask" / f"{names[i]}.png"), mask, png_params):
                raise SynthError(f"could not write mask frame {i}")
            return obj_poses

        obj_lines: list[str] = []
        n = len(times)
        with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
            for i, obj_poses in enumerate(_progress(pool.map(render_frame, range(n)), n, progress)):
                obj_lines += [_pose_line(stamps[i], T, f"{k + 1} ") for k, T in enumerate(obj_poses)]
        w, h = int(config.width), int(config.height)
        _write_lines(
            tmp / "rgb.txt",
            [f"# color images ({kind}), {w}x{h}, synthetic", "# timestamp filename"]
            + [f"{n} rgb/{n}.{ext}" for n in names],
        )
        _write_lines(
            tmp / "depth.txt",
            ["# depth maps, 16-bit PNG, depth[m] = value/5000, 0 = invalid, synthetic", "# timestamp filename"]
            + [f"{n} depth/{n}.png" for n in names],
        )
        _write_lines(
            tmp / "groundtruth.txt",
            ["# camera-to-world poses (exact, synthetic), TUM order", "# timestamp tx ty tz qx qy qz qw"]
            + [_pose_line(ts, T) for ts, T in zip(stamps, poses, strict=True)],
        )
        fx, fy, cx, cy = config.intrinsics()
        _write_lines(tmp / "calibration.txt", [f"{fx!r} {fy!r} {cx!r} {cy!r}"])
        if dynamic:
            _write_lines(
                tmp / "mask.txt",
                ["# moving-object masks, 8-bit PNG, 0 = static, k = moving object k (1-based)",
                 "# timestamp filename"]
                + [f"{n} mask/{n}.png" for n in names],
            )  # fmt: skip
            _write_lines(
                tmp / "objects.txt",
                ["# object-to-world poses of the moving objects (exact)",
                 "# timestamp object_id tx ty tz qx qy qz qw"]
                + obj_lines,
            )  # fmt: skip
        (tmp / "README.txt").write_text(_readme(config, len(objects) - 6), encoding="utf-8")
        _check_target(out_dir, overwrite)
        if out_dir.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
            os.replace(out_dir, trash / "old")
            os.replace(tmp, out_dir)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info(
        "wrote %d synthetic frames (%dx%d) to %s in %.2f s",
        len(times),
        config.width,
        config.height,
        out_dir,
        time.perf_counter() - t_start,
    )
    return out_dir


def _write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
