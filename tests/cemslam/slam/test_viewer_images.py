"""The viewer's flow images and JPEG coding, on flows with known colours."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cemslam.slam.viewer_images import flow_arrows, flow_to_rgb, jpeg


def _hue_deg(rgb: np.ndarray) -> float:
    return 2.0 * float(cv2.cvtColor(rgb[None, None], cv2.COLOR_RGB2HSV)[0, 0, 0])


def test_flow_colours_code_direction_and_length() -> None:
    flow = np.zeros((4, 8, 2), np.float32)
    flow[0, 0] = (10.0, 0.0)   # right, full length
    flow[0, 1] = (0.0, 10.0)   # down (image v axis), full length
    flow[0, 2] = (-20.0, 0.0)  # left, beyond full length: saturates
    flow[0, 3] = (5.0, 0.0)    # right, half length
    flow[0, 4] = (np.nan, 1.0)  # invalid: black
    rgb = flow_to_rgb(flow, max_px=10.0)
    assert rgb.shape == (4, 8, 3) and rgb.dtype == np.uint8
    assert (rgb[1:] == 0).all() and (rgb[0, 5:] == 0).all()  # no motion: black
    assert tuple(rgb[0, 0]) == (255, 0, 0)  # hue 0: red
    assert _hue_deg(rgb[0, 1]) == pytest.approx(90.0, abs=2.0)
    assert _hue_deg(rgb[0, 2]) == pytest.approx(180.0, abs=2.0) and rgb[0, 2].max() == 255
    assert rgb[0, 3].max() == pytest.approx(127, abs=1) and _hue_deg(rgb[0, 3]) == pytest.approx(0.0, abs=2.0)
    assert (rgb[0, 4] == 0).all()


def test_flow_arrows_sample_a_grid() -> None:
    h, w, s = 32, 48, 16
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    flow = np.stack([u, -v], axis=2)  # each vector names its pixel
    flow[8, 24] = np.nan
    origins, vectors = flow_arrows(flow, s)
    assert len(origins) == (h // s) * (w // s) - 1  # (the non-finite one is left out)
    np.testing.assert_array_equal(vectors[:, 0], origins[:, 0] - 0.5)
    np.testing.assert_array_equal(vectors[:, 1], -(origins[:, 1] - 0.5))
    assert set(origins[:, 0] - 0.5) == {8.0, 24.0, 40.0} and set(origins[:, 1] - 0.5) == {8.0, 24.0}


def test_jpeg_round_trip() -> None:
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :16] = (200, 30, 30)
    data = jpeg(rgb, 95)
    assert data[:2] == b"\xff\xd8"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.abs(back.astype(int) - rgb).max() < 40 and np.abs(back.astype(int) - rgb).mean() < 4


@pytest.mark.parametrize("call", [lambda: flow_to_rgb(np.zeros((4, 4, 3)), 1.0), lambda: flow_to_rgb(np.zeros((4, 4, 2)), 0),
                                  lambda: flow_arrows(np.zeros((4, 4)), 2), lambda: jpeg(np.zeros((4, 4)), 90)])
def test_bad_shapes_are_value_errors(call) -> None:  # noqa: ANN001
    with pytest.raises(ValueError):
        call()
