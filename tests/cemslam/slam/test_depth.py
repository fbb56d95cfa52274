"""The depth a run uses: the sensor's, else predicted; the static part without moving pixels."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cemslam.errors import CemslamError
from cemslam.slam.depth import frame_depth, static_depth


def test_static_depth() -> None:
    depth = np.full((2, 3), 1.5, np.float32)
    assert static_depth(depth, None) is depth
    mask = np.array([[True, False, False], [False, False, True]])
    out = static_depth(depth, mask)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, [[0.0, 1.5, 1.5], [1.5, 1.5, 0.0]])
    np.testing.assert_array_equal(depth, 1.5)  # the input is left alone


def test_frame_depth_sensor_or_predicted() -> None:
    rgb = np.zeros((2, 3, 3), np.uint8)
    sensor = SimpleNamespace(index=0, rgb=rgb, depth_m=np.ones((2, 3), np.float32))
    assert frame_depth(sensor, lambda _: pytest.fail("no prediction for a frame with depth")) is sensor.depth_m
    colour_only = SimpleNamespace(index=4, rgb=rgb, depth_m=None)
    np.testing.assert_array_equal(frame_depth(colour_only, lambda im: np.full(im.shape[:2], 2.0, np.float32)), 2.0)
    with pytest.raises(CemslamError, match="frame 4: no depth"):
        frame_depth(colour_only, None)
