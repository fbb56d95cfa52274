"""Flow sources: `make_flow` builds the flow of ``config.method``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cemslam.frontend.flow_sources import make_flow
from cemslam.frontend.frame_preparation import prepare_working_frame
from cemslam.frontend.odometry_config import OdometryConfig

K = np.array([100.0, 100.0, 39.5, 29.5])


def test_the_classical_flow_follows_a_shift() -> None:
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (60, 90)).astype(np.uint8), (0, 0), 1.5)
    depth = np.full((60, 80), 2.0, np.float32)
    ref = prepare_working_frame(np.ascontiguousarray(tex[:, 5:85]), depth, K)
    cur = prepare_working_frame(np.ascontiguousarray(tex[:, 2:82]), depth, K)  # the scene moved 3 px right
    flow = make_flow(OdometryConfig(method="classical"))(ref, cur)
    assert flow.shape == (60, 80, 2) and flow.dtype == np.float32
    np.testing.assert_allclose(np.median(flow[10:-10, 10:-10].reshape(-1, 2), axis=0), [3.0, 0.0], atol=0.2)


@pytest.mark.parametrize("method", ["cemnet", "cemnet2"])
def test_the_learned_flow_needs_the_colour_image(method: str) -> None:
    pytest.importorskip("torch")
    gray, depth = np.zeros((48, 64), np.uint8), np.full((48, 64), 2.0, np.float32)
    ref = prepare_working_frame(gray, depth, K)  # no rgb
    with pytest.raises(ValueError, match="rgb"):
        make_flow(OdometryConfig(method=method))(ref, ref)

