"""RunReport.to_dict: the report.json keys in their order; the timing section."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam import __version__
from cemslam.slam.outputs import OUTPUT_FILES
from cemslam.slam.run_report import TIMING_NOTE, RunReport, RunTiming, loop_closures_report

KEYS = ["cemslam_version", "sequence", "n_frames", "n_frames_in_sequence", "n_poses_written", "keyframes", "timing",
        "frontend", "backend", "model", "depth", "lens_distortion", "tracking_gaps", "skipped_frames", "repeated_frames",
        "keyframe_marginals", "loop_closures", "input_checks", "metrics", "files"]


def _report(**kw) -> RunReport:  # noqa: ANN003
    timing = RunTiming(total_s=4.0, frontend_s=3.0, frame_s=[0.1, 0.2, 0.3, 0.4], n_frames=4)
    return RunReport(sequence="seq", n_frames=4, n_frames_in_sequence=5, n_poses_written=4, keyframes=2,
                     timing=timing, frontend={"name": "x"}, backend={"n_poses": 2}, model={"enabled": False},
                     depth={"source": "sensor"}, tracking_gaps=[], skipped_frames=[], repeated_frames={"n": 0},
                     keyframe_marginals=[], loop_closures=[], **kw)


def test_keys_in_the_file_order() -> None:
    d = _report().to_dict()
    assert list(d) == KEYS
    assert d["cemslam_version"] == __version__ and d["metrics"] is None
    assert d["files"] == OUTPUT_FILES and d["files"] is not OUTPUT_FILES  # a copy per report


def test_metrics_error_comes_last_and_only_when_set() -> None:
    d = _report(metrics_error="no overlap").to_dict()
    assert list(d) == [*KEYS, "metrics_error"] and d["metrics_error"] == "no overlap"


def test_timing() -> None:
    t = _report().to_dict()["timing"]
    assert list(t) == ["total_s", "frontend_s", "backend_s", "fps", "frame_ms", "note"]
    assert (t["total_s"], t["frontend_s"], t["backend_s"], t["fps"]) == (4.0, 3.0, 1.0, 1.0)
    assert t["frame_ms"] == {"p50": pytest.approx(250.0), "p90": pytest.approx(370.0), "p99": pytest.approx(397.0),
                             "max": pytest.approx(400.0)}
    assert t["note"] == TIMING_NOTE


def test_loop_closures_report() -> None:
    from cemslam.backend.loop_closure import LoopClosure

    c = LoopClosure(i=3, j=40, T_i_j=np.eye(4), cov_v_omega=np.eye(6), n_inliers=55, inlier_ratio=0.8,
                    rms_reproj_px=1.5, appearance_score=0.3)
    assert loop_closures_report([c]) == [{"i": 3, "j": 40, "n_inliers": 55, "inlier_ratio": 0.8, "rms_reproj_px": 1.5,
                                          "appearance_score": 0.3}]
