"""Tests of `cemslam.synth.render.Renderer` on hand-built scenes with known depth."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from cemslam.synth.config import SynthConfig
from cemslam.synth.render import Renderer
from cemslam.synth.scene import Material, SceneObject
from cemslam.synth.texture import SolidTexture


def _material() -> Material:
    return Material(base=np.array([0.7, 0.6, 0.5]), alt=np.array([0.3, 0.5, 0.7]), stripe_dir=np.array([1.0, 0, 0]),
                    stripe_period=0.0, stripe_duty=0.2, checker_m=0.0, offset=np.zeros(3))


def _wall(z: float, half: float = 10.0, slope_x: float = 0.0) -> SceneObject:
    """Quad in the plane ``z = z0 + slope_x * x`` (world = camera frame here), ``|x|, |y| <= half``."""
    xy = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    v = np.column_stack([xy, z + slope_x * xy[:, 0]])
    return SceneObject("quad", v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32), _material(), np.eye(4))


def _box(centre: np.ndarray, half: float) -> SceneObject:
    v = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) * half
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int32)
    T = np.eye(4)
    T[:3, 3] = centre
    obj = SceneObject("box", v, f, _material(), T, radius=half * np.sqrt(3), moving=True)
    obj.motion_amp, obj.motion_freq, obj.motion_phase = np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3))
    return obj


CFG = SynthConfig(width=32, height=24)


def _render(objects: list[SceneObject], config: SynthConfig = CFG) -> tuple[np.ndarray, ...]:
    r = Renderer(config, objects, SolidTexture(np.random.default_rng(0)))
    bgr, depth, mask, poses = r.render(np.eye(4), 0.0, np.random.default_rng(0))
    return bgr, depth, mask, poses


def test_fronto_parallel_wall_has_constant_z_depth() -> None:
    bgr, depth, mask, poses = _render([_wall(2.0)])
    assert bgr.shape == (24, 32, 3) and bgr.dtype == np.uint8 and depth.dtype == np.uint16
    assert np.all(depth == 10000)  # z-depth 2 m at 5000 per metre, also at the image corners
    assert np.all(mask == 0) and poses == [] and bgr.min() > 0


def test_slanted_wall_depth_follows_the_plane() -> None:
    _, depth, _, _ = _render([_wall(2.0, slope_x=0.5)])
    fx, _, cx, _ = CFG.intrinsics()
    x_over_z = (np.arange(32) - cx) / fx
    z = 2.0 / (1.0 - 0.5 * x_over_z)  # z = 2 + 0.5 x with x = z (u - cx) / fx
    np.testing.assert_allclose(depth, np.broadcast_to(np.rint(z * 5000), (24, 32)), atol=1)


def test_far_and_missed_pixels_are_zero() -> None:
    _, depth, _, _ = _render([_wall(2.0)], SynthConfig(width=32, height=24, depth_max_m=1.5))
    assert np.all(depth == 0)
    bgr, depth, _, _ = _render([_wall(2.0, half=0.5)])  # covers |u - cx| < 0.25 fx = 7.3 px
    assert depth[12, 16] == 10000 and depth[12, 0] == 0 and np.all(bgr[12, 0] == 0)


def test_moving_box_mask_and_depth() -> None:
    bgr, depth, mask, poses = _render([_wall(3.0), _box(np.array([0.0, 0.0, 1.5]), 0.2)])
    assert len(poses) == 1 and np.array_equal(poses[0][:3, 3], [0.0, 0.0, 1.5])
    assert mask[12, 16] == 1 and depth[12, 16] == 6500  # front face at z = 1.3 m
    assert mask[0, 0] == 0 and depth[0, 0] == 15000
    assert np.all((mask == 1) == (depth == 6500))


def test_import_does_not_load_open3d() -> None:
    code = "import sys, cemslam.synth; assert 'open3d' not in sys.modules, 'open3d imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
