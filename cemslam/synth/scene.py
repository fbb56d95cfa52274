"""The synthetic room: objects with their materials, the camera trajectory and the scene layout.

The room spans x in [-2, 2] m, y in [-1.5, 1.5] m, z in [0, 3] m (world z up). The camera moves along a smooth
sum-of-sinusoids path around a mean position, looking at a wandering point; static boxes and spheres and
independently moving boxes are placed clear of every position the camera can reach.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from cemslam.errors import SynthError
from cemslam.synth.config import SynthConfig

logger = logging.getLogger(__name__)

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


@dataclass
class Material:
    """Solid-texture parameters of one object (all in metres / linear RGB in [0, 1])."""

    base: np.ndarray  # (3,)
    alt: np.ndarray  # (3,)
    stripe_dir: np.ndarray  # (3,) unit
    stripe_period: float  # metres; 0 = no stripes
    stripe_duty: float
    checker_m: float  # floor-style checkerboard tile size, metres; 0 = none
    offset: np.ndarray  # (3,) noise-domain offset, metres


@dataclass
class SceneObject:
    """One mesh of the scene (a room face, a box or a sphere) with its material and (for moving boxes) motion."""

    kind: str  # "box" | "quad" | "sphere"
    mesh_vertices: np.ndarray  # (V, 3) in the object frame, metres
    mesh_triangles: np.ndarray  # (F, 3) int
    material: Material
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
    """UV sphere of ``radius`` metres centred at the origin (Open3D's, 32 segments), vertices and triangles."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=32)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int32)


def _random_colour(rng: np.random.Generator, sat: tuple[float, float], val: tuple[float, float]) -> np.ndarray:
    """A random RGB colour (3,) in [0, 1] from an HSV draw."""
    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(*sat)
    v = rng.uniform(*val)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _random_material(rng: np.random.Generator, stripes: bool, checker_m: float = 0.0) -> Material:
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return Material(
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
class Wander:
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


def _random_wander(rng: np.random.Generator, k: int, dims: int, freq_hz: tuple[float, float]) -> Wander:
    return Wander(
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


class CameraTrajectory:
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


def check_camera_in_room(positions: np.ndarray) -> None:
    """Check that camera positions (N, 3), metres (world), keep the wall margin.

    Raises:
        SynthError: a position is closer than ``_CAM_WALL_MARGIN_M`` to a wall, the floor or the ceiling.
    """
    if np.any(positions < ROOM_MIN + _CAM_WALL_MARGIN_M) or np.any(positions > ROOM_MAX - _CAM_WALL_MARGIN_M):
        raise SynthError("the camera trajectory leaves the room; lower mean_speed_mps or raise motion_freq_hz")


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))


def build_scene(config: SynthConfig, rng: np.random.Generator, traj: CameraTrajectory) -> list[SceneObject]:
    """Lay out the room for ``config``: its six faces, then the moving boxes, then the static objects.

    Objects keep clear of the walls, of each other and of every camera position ``traj`` can reach; static
    objects that do not fit are left out (logged). The list index is the object's Open3D geometry id.

    Raises:
        SynthError: the moving boxes' paths do not fit in the room.
    """
    objects: list[SceneObject] = []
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
        objects.append(SceneObject("quad", v, f, mat, np.eye(4), radius=0.0))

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
        obj = SceneObject("box", v, f, _random_material(mrng, stripes=True), T, radius=r, moving=True)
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
            objects.append(SceneObject("box", v, f, _random_material(rng, stripes=True), T, radius=r))
        else:  # floating sphere
            radius = float(rng.uniform(0.15, 0.35))
            c = place(radius, (0.4, 2.4), 0.0)
            if c is None:
                skipped += 1
                continue
            v, f = _sphere_mesh(radius)
            T = np.eye(4)
            T[:3, 3] = c
            objects.append(SceneObject("sphere", v, f, _random_material(rng, stripes=i % 4 == 1), T, radius=radius))

    if skipped:
        logger.warning("%d of %d static objects did not fit the room and were left out", skipped, config.n_static_objects)
    return objects
