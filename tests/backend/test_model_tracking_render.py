"""Tests of `cemslam.backend.model_tracking`: `KeyframeModel`'s ray cast is complete and repeatable, and so is `align`.

Open3D 0.20's ray cast drops, in thread order, the range-map fragments that do not fit a buffer it only grows after
a call that overflowed it, so without `KeyframeModel`'s reservation the first render after an integration (and any
render that needs more fragments than all before it) has thousands of random holes; its ICP sums in a parallel
reduction, so only a serial one repeats to the bit (on a one-core machine `test_align_is_repeatable` cannot
fail). The scene is analytic: a camera inside a closed box room (x in [-1.2, 1.0], y in [-0.9, 0.8], z in
[-0.3, 2.2] m) looking at a 0.4 m cube, exact z-depth at 160x120 pixels, fx = fy = 140, cx = 80, cy = 60, a 1 cm
model.
"""

from __future__ import annotations

import analytic_room as room
import numpy as np
import pytest
from analytic_room import T_TRUE, H, K, W

from cemslam.backend.model_tracking import KeyframeModel, ModelTrackingConfig
from cemslam.geometry.lie import se3_exp

T_FIRST = T_TRUE
T_SECOND = T_FIRST @ se3_exp(np.array([0.05, 0.0, 0.0, 0.0, 0.3, 0.0]))  # 17 deg to the side

def _model() -> KeyframeModel:
    """A 1 cm model of the view from ``T_FIRST`` that renders every voxel fused at least once, with the integration
    offsets that make the rendered surface the integrated one."""
    config = ModelTrackingConfig(voxel_m=0.01, weight_threshold=1.0, integration_pixel_offset=0.5,
                                 integration_voxel_offset=-0.5)
    model = KeyframeModel(config)
    model.integrate(room.depth(T_FIRST), K, T_FIRST)
    return model


def _render(model: KeyframeModel, T_world_cam: np.ndarray, hint: bool) -> np.ndarray:
    return model.render_depth(K, T_world_cam, W, H, depth_hint_m=room.depth(T_world_cam) if hint else None)


@pytest.mark.parametrize("hint", [False, True])
def test_first_render_after_integration_equals_later_renders(hint: bool) -> None:
    """Three renders of one model, and the first render of a second model built alike, are identical."""
    model = _model()
    first = _render(model, T_FIRST, hint)
    assert np.count_nonzero(first > 0) > 0.9 * W * H
    for _ in range(2):
        np.testing.assert_array_equal(_render(model, T_FIRST, hint), first)
    np.testing.assert_array_equal(_render(_model(), T_FIRST, hint), first)


def test_render_of_a_larger_view_equals_later_renders() -> None:
    """A render that needs more of Open3D's range map than every render before it (a hint that covers more blocks
    than the hints before it; here after a second keyframe) is complete too: it equals a fresh model's render."""
    model = _model()
    half = room.depth(T_FIRST)
    half[:, W // 2:] = 0.0
    model.render_depth(K, T_FIRST, W, H, depth_hint_m=half)
    model.integrate(room.depth(T_SECOND), K, T_SECOND)
    model.render_depth(K, T_SECOND, W, H, depth_hint_m=half)
    first = _render(model, T_FIRST, hint=True)
    for _ in range(2):
        np.testing.assert_array_equal(_render(model, T_FIRST, hint=True), first)
    fresh = _model()
    fresh.integrate(room.depth(T_SECOND), K, T_SECOND)
    np.testing.assert_array_equal(_render(fresh, T_FIRST, hint=True), first)
    assert np.count_nonzero(first > 0) > 0.9 * W * H


def test_render_matches_the_scene() -> None:
    """The first render is the scene's depth (within half a voxel) wherever the model was seen."""
    model = _model()
    rendered = _render(model, T_FIRST, hint=True)
    truth = room.depth(T_FIRST)
    hit = rendered > 0
    assert np.count_nonzero(hit) > 0.9 * W * H
    assert np.median(np.abs(rendered[hit] - truth[hit])) < 0.005


def test_align_is_repeatable() -> None:
    """Aligning the same frame to the same model from the same prediction gives the same pose, bit for bit."""
    model = _model()
    model.integrate(room.depth(T_SECOND), K, T_SECOND)
    T_pred = T_FIRST @ se3_exp(np.array([0.009, -0.012, 0.0, 0.0, 0.0, np.radians(1.0)]))
    first = model.align(room.depth(T_FIRST), K, T_pred)
    assert first is not None, model.last_reject
    for _ in range(4):
        again = model.align(room.depth(T_FIRST), K, T_pred)
        assert again is not None
        np.testing.assert_array_equal(again.T_world_cam, first.T_world_cam)
