"""The keyframe model in a worker process: requests served in order, one reply each, errors sent back."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import analytic_room as room
import pytest
from analytic_room import PERTURB, T_TRUE, K

from cemslam.backend.model_tracking import ModelTrackingConfig
from cemslam.errors import CemslamError
from cemslam.slam.model_factors import ModelFactors
from cemslam.slam.model_worker import ModelProcess


def test_the_worker_fuses_aligns_and_reports_in_order() -> None:
    proc = ModelProcess(ModelTrackingConfig())
    try:
        depth = room.depth(T_TRUE)
        proc.send_align(depth, K, T_TRUE)  # nothing fused yet
        proc.send_integrate(depth, K, T_TRUE)
        proc.send_integrate(depth, K, T_TRUE)  # (twice: a warm render of the same view, see test_model_tracking)
        proc.send_align(depth, K, T_TRUE @ PERTURB)
        proc.send_report()
        assert proc.receive("align") == (None, "empty")
        res, reject = proc.receive("align")  # (the integrate replies in between are read and dropped)
        assert res is not None and reject is None
        dt, dr = room.pose_errors(T_TRUE, res.T_world_cam)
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


def test_the_worker_runs_open3d_on_the_threads_it_is_given() -> None:
    proc = ModelProcess(ModelTrackingConfig(), threads=1)
    try:
        proc.send_report()
        assert proc.receive("report")["threads"] == 1
    finally:
        proc.close()


def test_a_worker_that_is_gone_is_an_error_not_a_hang() -> None:
    proc = ModelProcess(ModelTrackingConfig())
    try:
        proc._proc.terminate()
        proc._proc.join(timeout=10)
        proc.send_integrate(room.depth(T_TRUE), K, T_TRUE)  # (queued for the sender thread, which finds the pipe broken)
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


def test_the_worker_imports_open3d_without_plotly_and_dash() -> None:
    # In a fresh interpreter, as the spawned worker: what the placeholder leaves out, and that Open3D still works.
    code = textwrap.dedent("""
        import sys
        from cemslam.slam.model_worker import _without_plotly_drawing
        _without_plotly_drawing()
        import open3d
        print(sorted(m for m in ("dash", "plotly") if m in sys.modules))
        print(open3d.t.geometry.VoxelBlockGrid.__name__)
        try:
            open3d.visualization.draw_plotly([])
        except RuntimeError as e:
            print("RuntimeError", "not available" in str(e))
        _without_plotly_drawing()  # a second call keeps the placeholder
        print(sys.modules["open3d.visualization.draw_plotly"].__doc__.startswith("Placeholder"))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    assert out.split("\n")[:4] == ["[]", "VoxelBlockGrid", "RuntimeError True", "True"], out
