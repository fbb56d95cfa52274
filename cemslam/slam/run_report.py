"""The run report (``report.json``, ``RunResult.report``): what a run did, how well and how fast."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cemslam import __version__
from cemslam.backend.loop_closure import LoopClosure
from cemslam.slam.outputs import OUTPUT_FILES

TIMING_NOTE = ("wall clock of the whole run (reading, front end, pose graph), excluding evaluation and writing; "
               "frame_ms: per-frame wall clock while streaming (waiting for the frame + tracking it)")


@dataclass
class RunTiming:
    """Wall-clock time of a run's tracking and optimisation (s); see `TIMING_NOTE`."""

    total_s: float
    """From the first frame to the final optimum."""
    frontend_s: float
    """Streaming the frames (reading, front end, incremental back end)."""
    frame_s: Sequence[float]
    """Per streamed frame: waiting for it (read, prepare, flow) + tracking it, s."""
    n_frames: int
    """Frames tracked (for the frame rate)."""

    def to_dict(self) -> dict[str, Any]:
        """The ``timing`` section of the report."""
        frame_ms = 1000.0 * np.asarray(self.frame_s)
        return {
            "total_s": self.total_s,
            "frontend_s": self.frontend_s,
            "backend_s": self.total_s - self.frontend_s,
            "fps": self.n_frames / self.total_s,
            "frame_ms": {"p50": float(np.percentile(frame_ms, 50)), "p90": float(np.percentile(frame_ms, 90)),
                         "p99": float(np.percentile(frame_ms, 99)), "max": float(frame_ms.max())},
            "note": TIMING_NOTE,
        }


def loop_closures_report(loops: Sequence[LoopClosure]) -> list[dict[str, Any]]:
    """The ``loop_closures`` section: keyframes and the PnP statistics of each closure."""
    return [{"i": c.i, "j": c.j, "n_inliers": c.n_inliers, "inlier_ratio": c.inlier_ratio,
             "rms_reproj_px": c.rms_reproj_px, "appearance_score": c.appearance_score} for c in loops]


@dataclass
class RunReport:
    """Everything ``report.json`` holds; `to_dict` gives its keys in the file's order."""

    sequence: str
    n_frames: int
    """Frames tracked (bad frames skipped)."""
    n_frames_in_sequence: int
    n_poses_written: int
    """Poses in the output trajectories (tracked and repeated frames)."""
    keyframes: int
    timing: RunTiming
    frontend: dict[str, Any]
    """``name``, ``failures``, the mean quality of the frame-to-frame edges (`EdgeLog.summary`), ``keyframe_edges``."""
    backend: dict[str, Any]
    """`PoseGraph.last_stats` of the final optimisation, and under ``gating`` `ChainGate.report`."""
    model: dict[str, Any]
    """`ModelFactors.report`."""
    depth: dict[str, Any]
    """``{"source": "sensor"}`` or `TimedDepthPredictor.report`."""
    tracking_gaps: list[dict[str, Any]]
    skipped_frames: list[dict[str, Any]]
    repeated_frames: dict[str, Any]
    keyframe_marginals: list[dict[str, Any]]
    loop_closures: list[dict[str, Any]]
    input_checks: list[dict[str, Any]] = field(default_factory=list)
    """`CheckResult.to_dict` of each check on the input (`cemslam.io.input_checks`): ``check``, ``ok``,
    ``message``, ``details``."""
    lens_distortion: dict[str, Any] = field(default_factory=lambda: {"undistorted": False, "coefficients": {}})
    """`cemslam.io.undistort.distortion_report`: the coefficients the images were undistorted with, if any."""
    metrics: dict[str, Any] | None = None
    """``{"raw": ..., "optimized": ...}`` (`cemslam.evaluation.metrics.evaluate`), None without ground truth."""
    metrics_error: str | None = None
    """Why there are no metrics although there is ground truth; the key is left out when None."""
    files: dict[str, str] = field(default_factory=lambda: dict(OUTPUT_FILES))
    """Output file name -> what it holds."""
    cemslam_version: str = __version__

    def to_dict(self) -> dict[str, Any]:
        """The report as written to ``report.json`` (plain dicts and lists, the file's key order)."""
        out: dict[str, Any] = {
            "cemslam_version": self.cemslam_version,
            "sequence": self.sequence,
            "n_frames": self.n_frames,
            "n_frames_in_sequence": self.n_frames_in_sequence,
            "n_poses_written": self.n_poses_written,
            "keyframes": self.keyframes,
            "timing": self.timing.to_dict(),
            "frontend": self.frontend,
            "backend": self.backend,
            "model": self.model,
            "depth": self.depth,
            "lens_distortion": self.lens_distortion,
            "tracking_gaps": self.tracking_gaps,
            "skipped_frames": self.skipped_frames,
            "repeated_frames": self.repeated_frames,
            "keyframe_marginals": self.keyframe_marginals,
            "loop_closures": self.loop_closures,
            "input_checks": self.input_checks,
            "metrics": self.metrics,
            "files": self.files,
        }
        if self.metrics_error is not None:
            out["metrics_error"] = self.metrics_error
        return out
