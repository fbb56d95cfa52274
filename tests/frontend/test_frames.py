"""Tests for cemslam.frontend.frames: the records' defaults (a fresh `TrackingQuality` is a failure)."""

from __future__ import annotations

import math

import numpy as np

from cemslam.frontend import odometry
from cemslam.frontend.frames import Odometry, PreparedFrame, TrackingQuality


def test_tracking_quality_defaults_to_failed() -> None:
    q = TrackingQuality()
    assert not q.ok and not q.converged and q.n_points == 0
    assert math.isnan(q.rms_residual_px) and math.isinf(q.condition_number)


def test_records() -> None:
    f = PreparedFrame(np.zeros((2, 3), np.uint8), np.zeros((2, 3), np.float32), np.ones(4))
    assert f.index == -1 and f.rgb is None and f.dynamic_mask is None
    o = Odometry(np.eye(4), np.eye(6), TrackingQuality(ok=True))
    assert o.quality.ok and o.dynamic_mask is None
    assert odometry.PreparedFrame is PreparedFrame and odometry.Odometry is Odometry
    assert odometry.TrackingQuality is TrackingQuality
