"""The keyframe model in a worker process: requests served in order, one reply each, errors sent back."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.model_tracking import ModelTrackingConfig
from cemslam.errors import CemslamError
from cemslam.geometry.lie import rotation_angle_deg, se3_exp, se3_inv
from cemslam.slam.model_factors import ModelFactors
from cemslam.slam.model_worker import ModelProcess

# The analytic room-corner scene of tests/backend/test_model_tracking.py (there in detail).
W, H = 160, 120
K = np.array([140.0, 140.0, 80.0, 60.0])
ROOM = (np.array([-1.2, -0.9, -0.3]), np.array([1.0, 0.8, 2.2]))
CUBE = (np.array([0.05, 0.0, 1.05]), np.array([0.45, 0.4, 1.45]))
T_TRUE = se3_exp(np.array([0.1, 0.05, 0.2, 0.15, -0.3, 0.1]))
PERTURB = se3_exp(np.array([0.009, -0.012, 0.0, 0.0, 0.0, np.radians(1.0)]))  # 1.5 cm and 1 deg off


def _depth(T_world_cam: np.ndarray) -> np.ndarray:
    """Exact z-depth of the room and cube seen from ``T_world_cam``."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones((H, W))], -1) @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = ROOM
        t = np.min(np.where(d > 0, (hi - o) / d, (lo - o) / d), -1)
        t1, t2 = (CUBE[0] - o) / d, (CUBE[1] - o) / d
        t_in, t_out = np.max(np.minimum(t1, t2), -1), np.min(np.maximum(t1, t2), -1)
        t = np.where((t_in <= t_out) & (t_in > 0), np.minimum(t, t_in), t)
    return t.astype(np.float32)


def _errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    D = se3_inv(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])


def test_the_worker_fuses_aligns_and_reports_in_order() -> None:
    proc = ModelProcess(ModelTrackingConfig())
    try:
        depth = _depth(T_TRUE)
        proc.send_align(depth, K, T_TRUE)  # nothing fused yet
        proc.send_integrate(depth, K, T_TRUE)
        proc.send_integrate(depth, K, T_TRUE)  # (twice: a warm render of the same view, see test_model_tracking)
        proc.send_align(depth, K, T_TRUE @ PERTURB)
        proc.send_report()
        assert proc.receive("align") == (None, "empty")
        res, reject = proc.receive("align")  # (the integrate replies in between are read and dropped)
        assert res is not None and reject is None
        dt, dr = _errors(T_TRUE, res.T_world_cam)
        assert dt < 0.01 and dr < 0.3, (dt, dr)  # from 1.5 cm and 1 deg off
        size = proc.receive("report")
        assert size["n_integrated"] == 2 and size["n_blocks"] > 0 and size["block_bytes"] > 0
        with pytest.raises(ValueError, match="no align request"):
            proc.receive("align")
        proc.send_integrate(depth[:, :-1, None], K, T_TRUE)  # a bad request: the worker answers with its error
        with pytest.raises(CemslamError, match="keyframe model"):
            proc.receive("integrate")
        proc.send_report()  # and goes on serving
        assert proc.receive("report")["n_integrated"] == 2
    finally:
        proc.close()
    assert not proc._proc.is_alive()


def test_a_worker_that_is_gone_is_an_error_not_a_hang() -> None:
    proc = ModelProcess(ModelTrackingConfig())
    try:
        proc._proc.terminate()
        proc._proc.join(timeout=10)
        proc.send_integrate(_depth(T_TRUE), K, T_TRUE)  # (queued for the sender thread, which finds the pipe broken)
        with pytest.raises(CemslamError, match="stopped unexpectedly"):
            proc.receive("integrate")
    finally:
        proc.close()


def test_an_unused_worker_is_not_waited_for() -> None:
    """A run too short to reach a second keyframe sends the worker nothing: its report asks nothing of it."""
    factors = ModelFactors(ModelTrackingConfig(), _NoGraph(), worker_process=True)
    factors.start()
    try:
        assert factors.process is not None and not factors.process.used
        report = factors.report()
        assert report["keyframes_fused"] == 0 and report["blocks"] == 0 and report["worker_process"] is True
        assert not factors.process.used
    finally:
        factors.release()
    assert factors.process is None


class _NoGraph:
    def add_between(self, *args: object, **kwargs: object) -> None:
        raise AssertionError("no factor expected")
