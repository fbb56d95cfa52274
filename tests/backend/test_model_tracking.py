"""Tests of `cemslam.backend.model_tracking`: keyframe-to-TSDF-model alignment, rendering, restarts, inputs.

The scene is analytic: the camera looks into the corner of a closed room (x in [-1.2, 1.0], y in [-0.9, 0.8],
z in [-0.3, 2.2] m, world frame) with a 0.4 m cube inside, so several non-parallel planes constrain all six
degrees of freedom of point-to-plane ICP. Depth is exact z-depth (0.71 to 2.38 m) at 160x120 pixels,
fx = fy = 140, cx = 80, cy = 60; pixel (u, v) looks along [(u - cx) / fx, (v - cy) / fy, 1].
"""

from __future__ import annotations

import analytic_room as room
import numpy as np
import pytest
from analytic_room import PERTURB, T_TRUE, H, K, W

from cemslam.backend.model_tracking import KeyframeModel, ModelAlignment, ModelTrackingConfig
from cemslam.geometry.lie import se3_exp

CONSISTENT = {"integration_pixel_offset": 0.5, "integration_voxel_offset": -0.5}  # see test_integration_offsets_...


def _model(voxel_m: float = 0.01, **kwargs: object) -> KeyframeModel:
    model = KeyframeModel(ModelTrackingConfig(voxel_m=voxel_m, **{**CONSISTENT, **kwargs}))
    model.integrate(room.depth(T_TRUE), K, T_TRUE)
    return model


def _align(model: KeyframeModel, depth_m: np.ndarray, T_world_cam_pred: np.ndarray) -> ModelAlignment | None:
    """``model.align`` after a warm-up render of the same view (the render that ``align`` does itself).

    Open3D 0.20's ``VoxelBlockGrid.ray_cast`` sizes its range-map fragment buffer on each call for the next one
    ("Could not generate full range map; allocated 100 fragments but needed 1714"): the first ray cast of a
    model fills only part of its range map, and which part depends on thread timing. That render has ~4700
    holes of 19200 pixels instead of ~480, and the alignment from it lands at a pose that varies by chance (1 cm
    voxels, 40 fresh models: 1.09-1.91 mm from the truth at the true pose, 1.57-2.66 mm from the perturbed one;
    2.89 mm seen once). After the warm-up, 50 fresh models gave 0.37 mm and 0.58 mm, within 1 um of each other.
    These tests check the alignment against a full render; the first-call holes are Open3D's.
    """
    if model.n_integrated:
        h, w = depth_m.shape
        model.render_depth(K, T_world_cam_pred, w, h, depth_hint_m=depth_m)
    return model.align(depth_m, K, T_world_cam_pred)


def test_scene_is_in_range() -> None:
    d = room.depth(T_TRUE)
    assert np.all(np.isfinite(d)) and 0.7 < d.min() and d.max() < 2.5


def test_empty_model_returns_none() -> None:
    model = KeyframeModel(ModelTrackingConfig())
    assert model.align(room.depth(T_TRUE), K, T_TRUE) is None
    assert model.last_reject == "empty"
    assert model.n_integrated == 0 and model.n_blocks == 0
    assert np.all(model.render_depth(K, T_TRUE, W, H) == 0)


@pytest.mark.parametrize(("voxel", "block_resolution"), [(0.005, 16), (0.01, 8), (0.02, 8)])
def test_align_recovers_true_pose_from_perturbed_prediction(voxel: float, block_resolution: int) -> None:
    """From 1.5 cm and 1 deg off, the alignment to a model of the same view lands within 2 mm + 0.2 voxel and 0.15 deg
    of the true pose, with the integration offsets (without them it was 12-25 mm off; see the next test). A voxel of
    5 mm needs 16-voxel blocks here: with 8-voxel blocks Open3D's ray cast leaves ~40 % holes at that size."""
    model = _model(voxel, block_resolution=block_resolution)
    pred = T_TRUE @ PERTURB
    res = _align(model, room.depth(T_TRUE), pred)
    assert res is not None, model.last_reject
    dt, dr = room.pose_errors(T_TRUE, res.T_world_cam)
    tol = 0.002 + 0.2 * voxel
    assert dt < tol and dr < 0.15, (dt, dr)
    assert 0.0 < res.fitness <= 1.0
    assert abs(res.correction_m - 0.015) < tol and abs(res.correction_deg - 1.0) < 0.15


@pytest.mark.parametrize("voxel", [0.01, 0.02])
def test_integration_offsets_undo_open3d_convention_mismatch(voxel: float) -> None:
    """Open3D 0.20's integration and ray cast disagree by half a pixel and half a voxel: without the offsets a frame
    aligned to a model of itself at the true pose moves by about a voxel; with them, by under 2.5 mm."""
    frame = room.depth(T_TRUE)
    plain = _model(voxel, integration_pixel_offset=0.0, integration_voxel_offset=0.0)
    fixed = _model(voxel)
    moved = [room.pose_errors(T_TRUE, _align(m, frame, T_TRUE).T_world_cam)[0] for m in (plain, fixed)]
    assert moved[0] > 0.7 * voxel and moved[1] < 0.0025, moved


def test_align_corrects_rotation_and_reports_consistent_fields() -> None:
    """The 1 degree of the prediction is removed, fitness is a fraction, and ``correction_m`` / ``_deg`` are the
    motion between the prediction and the result."""
    model = _model(0.01)
    pred = T_TRUE @ PERTURB
    res = _align(model, room.depth(T_TRUE), pred)
    assert res is not None, model.last_reject
    assert model.last_reject is None
    assert res.T_world_cam.shape == (4, 4) and res.T_world_cam.dtype == np.float64
    _, dr = room.pose_errors(T_TRUE, res.T_world_cam)
    assert dr < 0.3, dr
    assert 0.3 <= res.fitness <= 1.0
    moved_t, moved_r = room.pose_errors(pred, res.T_world_cam)
    assert res.correction_m == pytest.approx(moved_t, abs=1e-6)
    assert res.correction_deg == pytest.approx(moved_r, abs=1e-3)
    assert res.inlier_rmse_m >= 0.0


def test_unrelated_scene_rejected_for_fitness() -> None:
    """A wall at 0.6 m, nearer than anything in the model (>= 0.71 m, and 3 cm association gate): no fit."""
    model = _model(0.01)
    assert _align(model, np.full((H, W), 0.6, np.float32), T_TRUE) is None
    assert model.last_reject == "fitness"


def test_looking_away_from_model_rejected_for_fitness() -> None:
    """Turned 180 degrees the prediction sees none of the integrated surfaces. (Rendered with the frame's depth as
    the hint, as `align` does: the ray cast of every block, without a hint, has hung in Open3D in this file.)"""
    model = _model(0.01)
    away = T_TRUE @ se3_exp(np.array([0.0, 0.0, 0.0, 0.0, np.pi, 0.0]))
    assert np.all(model.render_depth(K, away, W, H, depth_hint_m=room.depth(away)) == 0)
    assert _align(model, room.depth(away), away) is None
    assert model.last_reject == "fitness"


def test_correction_above_limit_rejected() -> None:
    """The model fits well (fitness far above min_fitness) but moves the prediction more than 5 mm: the
    fitness test passes first, so the reason is "correction"."""
    model = _model(0.01, max_correction_m=0.005)
    pred = T_TRUE @ se3_exp(np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.0]))
    assert _align(model, room.depth(T_TRUE), pred) is None
    assert model.last_reject == "correction"
    model = _model(0.01, max_correction_deg=0.2)  # same for the angle: 1 degree off
    pred = T_TRUE @ se3_exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.radians(1.0)]))
    assert _align(model, room.depth(T_TRUE), pred) is None
    assert model.last_reject == "correction"


def test_render_depth_reproduces_input() -> None:
    voxel = 0.01
    model = _model(voxel)
    d = room.depth(T_TRUE)
    # Only the depth-hint path (the one align uses): without a hint Open3D's ray_cast has hung in this file
    # after earlier tests (see the report of this test). Warm-up: the first ray cast of a model fills only part
    # of Open3D's range map (see `_align`).
    model.render_depth(K, T_TRUE, W, H, depth_hint_m=d)
    for hint in (d, d):
        r = model.render_depth(K, T_TRUE, W, H, depth_hint_m=hint)
        assert r.shape == (H, W) and r.dtype == np.float32
        both = (r > 0) & (d > 0)
        assert both.mean() > 0.9  # 0.9748 in each of 100 renders (50 fresh models)
        assert np.median(np.abs(r - d)[both]) < 1.5 * voxel  # 2.10 mm in each of them
    # Masked half of the image: nothing there is rendered from the same pose.
    half = d.copy()
    half[:, : W // 2] = 0.0
    model2 = KeyframeModel(ModelTrackingConfig(voxel_m=voxel))
    model2.integrate(half, K, T_TRUE)
    model2.render_depth(K, T_TRUE, W, H, depth_hint_m=d)  # warm-up, as above
    r = model2.render_depth(K, T_TRUE, W, H, depth_hint_m=d)
    assert np.all(r[:, : W // 2 - 10] == 0)  # 10 px margin: the truncation band spills over the cut
    assert (r[:, W // 2 + 10:] > 0).mean() > 0.9  # 0.9710 in each of 50 fresh models (after the warm-up)


def test_max_blocks_restarts_model() -> None:
    model = _model(0.01, max_blocks=10)
    assert model.n_integrated == 1 and model.n_restarts == 0 and model.n_blocks > 10
    model.integrate(room.depth(T_TRUE), K, T_TRUE)
    assert model.n_restarts == 1 and model.n_integrated == 1
    big = _model(0.01)
    big.integrate(room.depth(T_TRUE), K, T_TRUE)
    assert big.n_restarts == 0 and big.n_integrated == 2


@pytest.mark.parametrize("kwargs", [
    {"voxel_m": -0.01}, {"voxel_m": 0.0}, {"iterations": []}, {"iterations": [0]}, {"iterations": [10, -1]},
    {"min_fitness": 1.5}, {"min_fitness": -0.1}, {"max_blocks": 0}, {"block_resolution": True},
    {"sigma_trans_m": float("nan")}, {"weight_threshold": -1.0}, {"integration_voxel_offset": float("inf")},
    {"integration_pixel_offset": "half"},
])
def test_bad_config_raises(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        ModelTrackingConfig(**kwargs)


def test_covariance_order() -> None:
    cfg = ModelTrackingConfig(sigma_trans_m=0.003, sigma_rot_deg=0.2)
    cov = cfg.covariance_v_omega()
    expected = np.diag([0.003**2] * 3 + [np.radians(0.2) ** 2] * 3)  # [v, omega], cemslam order
    np.testing.assert_allclose(cov, expected, rtol=1e-12, atol=0)
    assert cov.shape == (6, 6)


def test_bad_inputs_raise() -> None:
    model = _model(0.01)
    d = room.depth(T_TRUE)
    with pytest.raises(ValueError):
        model.align(d[..., None].repeat(3, -1), K, T_TRUE)
    with pytest.raises(ValueError):
        model.integrate(d[..., None].repeat(3, -1), K, T_TRUE)
    with pytest.raises(ValueError):
        model.align(d, K, np.eye(3))
    with pytest.raises(ValueError):
        model.integrate(d, K, np.eye(3))
    with pytest.raises(ValueError):
        model.integrate(d, K[:3], T_TRUE)
    with pytest.raises(ValueError):
        KeyframeModel().align(d[..., None].repeat(3, -1), K, T_TRUE)  # checked before the empty-model exit
    assert model.n_integrated == 1
