"""Tests of `cemslam.synth.scene`: sinusoid wander, camera trajectory, layout and object motion."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.errors import SynthError
from cemslam.synth.config import SynthConfig
from cemslam.synth.scene import ROOM_MAX, ROOM_MIN, CameraTrajectory, Wander, build_scene, check_camera_in_room


def test_wander_known_values() -> None:
    w = Wander(amp=np.array([[2.0]]), freq=np.array([[0.5]]), phase=np.array([[0.0]]), scale=1.5)
    np.testing.assert_allclose(w.value(np.array([0.0, 0.5, 1.0])), [[0.0], [3.0], [0.0]], atol=1e-12)
    np.testing.assert_allclose(w.rate(np.array([0.0, 1.0])), [[3.0 * np.pi], [-3.0 * np.pi]], atol=1e-12)
    np.testing.assert_allclose(w.bound(), [3.0])


def test_wander_rate_is_the_derivative() -> None:
    rng = np.random.default_rng(0)
    w = Wander(amp=rng.normal(size=(3, 2)), freq=rng.uniform(0.1, 1.0, size=(3, 2)), phase=rng.uniform(0, 6, size=(3, 2)))
    t, h = np.linspace(0.0, 5.0, 11), 1e-6
    np.testing.assert_allclose(w.rate(t), (w.value(t + h) - w.value(t - h)) / (2 * h), atol=1e-6)


def _traj(**kwargs: object) -> tuple[SynthConfig, CameraTrajectory]:
    cfg = SynthConfig(**kwargs)  # type: ignore[arg-type]
    return cfg, CameraTrajectory(cfg, np.random.default_rng([int(cfg.seed), 1]))


def test_trajectory_reaches_requested_speeds() -> None:
    cfg, traj = _traj(mean_speed_mps=0.3, mean_rot_speed_dps=25.0, seed=4)
    t = np.arange(0.0, 60.0, 1.0 / 30.0)  # the normalisation horizon
    T = traj.poses(t)
    R = T[:, :3, :3]
    np.testing.assert_allclose(np.einsum("tji,tjk->tik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    speed = np.linalg.norm(traj.pos.rate(t), axis=1).mean()
    assert speed == pytest.approx(0.3, rel=1e-12)
    rel = np.einsum("tji,tjk->tik", R[:-1], R[1:])
    angles = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angles.mean() * 30.0 == pytest.approx(25.0, abs=1e-3)
    lo, hi = traj.reach()
    assert np.all(T[:, :3, 3] >= lo - 1e-12) and np.all(T[:, :3, 3] <= hi + 1e-12)


def test_trajectory_prefix_and_determinism() -> None:
    _, a = _traj(seed=2)
    _, b = _traj(seed=2)
    t = np.arange(20) / 30.0
    np.testing.assert_array_equal(a.poses(t)[:5], b.poses(t[:5]))
    _, c = _traj(seed=3)
    assert not np.allclose(a.poses(t), c.poses(t))


def test_check_camera_in_room() -> None:
    check_camera_in_room(np.array([[0.0, 0.0, 1.5], [1.6, 1.1, 2.6]]))
    with pytest.raises(SynthError, match="leaves the room"):
        check_camera_in_room(np.array([[0.0, 0.0, 1.5], [1.7, 0.0, 1.5]]))  # 0.3 m from the x+ wall


def test_layout_keeps_clear_of_camera_walls_and_each_other() -> None:
    cfg, traj = _traj(n_static_objects=8, moving_objects=2, seed=1)
    objects = build_scene(cfg, np.random.default_rng([int(cfg.seed), 2]), traj)
    assert [o.kind for o in objects[:6]] == ["quad"] * 6
    movers = [o for o in objects if o.moving]
    assert len(movers) == 2 and all(o.kind == "box" for o in movers) and objects[6:8] == movers
    cam_lo, cam_hi = traj.reach()
    placed = objects[6:]
    for o in placed:
        c = o.T_world_obj[:3, 3]
        assert np.linalg.norm(np.maximum(0, np.maximum(cam_lo - c, c - cam_hi))) >= o.radius + 0.55 - 1e-9
        verts = o.mesh_vertices @ o.T_world_obj[:3, :3].T + c
        assert np.all(verts >= ROOM_MIN - 1e-9) and np.all(verts <= ROOM_MAX + 1e-9)
    statics = [o for o in placed if not o.moving]
    for i, a in enumerate(statics):
        for b in statics[i + 1 :]:
            assert np.linalg.norm(a.T_world_obj[:3, 3] - b.T_world_obj[:3, 3]) >= a.radius + b.radius - 1e-9
    for o in statics:
        if o.kind == "box":  # standing on the floor
            assert (o.mesh_vertices @ o.T_world_obj[:3, :3].T + o.T_world_obj[:3, 3])[:, 2].min() == pytest.approx(0.0)


def test_box_meshes_wind_outwards() -> None:
    cfg, traj = _traj(n_static_objects=2, seed=0)
    box = next(o for o in build_scene(cfg, np.random.default_rng(5), traj) if o.kind == "box")
    v = box.mesh_vertices[box.mesh_triangles]  # (F, 3, 3), object frame centred at the origin
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert len(normals) == 12 and np.all(np.einsum("ij,ij->i", normals, v.mean(axis=1)) > 0)


def test_moving_object_pose() -> None:
    cfg, traj = _traj(moving_objects=1, n_static_objects=0, seed=6)
    obj = next(o for o in build_scene(cfg, np.random.default_rng(7), traj) if o.moving)
    np.testing.assert_array_equal(obj.pose_at(0.0)[:3, :3], obj.T_world_obj[:3, :3])
    t = 1.25
    T = obj.pose_at(t)
    expect = obj.T_world_obj[:3, 3] + (obj.motion_amp * np.sin(2 * np.pi * obj.motion_freq[:, None] * t
                                                                 + obj.motion_phase)).sum(axis=0)
    np.testing.assert_allclose(T[:3, 3], expect, atol=1e-12)
    a = obj.yaw_rate * t
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(T[:3, :3], Rz @ obj.T_world_obj[:3, :3], atol=1e-12)
