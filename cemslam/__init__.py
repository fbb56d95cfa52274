"""cemslam: RGB-D visual odometry and SLAM with a continuous motion-field front end and a GTSAM back end.

The Python API (the CLI uses the same functions)::

    import cemslam

    result = cemslam.run("path/to/sequence", "out/run")          # a whole run: trajectories, report.json
    seq = cemslam.open_sequence("path/to/recording.bag")          # any reader: frames, intrinsics, ground truth
    tracker = cemslam.Tracker(cemslam.load_config())
    for frame in seq.frames():
        tracker.add_frame(frame.rgb, frame.depth_m, frame.intrinsics.as_array(), frame.timestamp_s)
        T_world_cam = tracker.T_world_cam_est[-1]                 # (4, 4) the online pose, as it comes
    T_world_cam_opt = tracker.finish()                            # frame k's optimized pose: T_world_cam_opt[k]

Names are imported on first use, so ``import cemslam`` stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = ["Config", "RunResult", "Tracker", "load_config", "open_sequence", "run"]

if TYPE_CHECKING:
    from pathlib import Path

    from cemslam.config import Config
    from cemslam.slam.pipeline import RunResult
    from cemslam.slam.tracker import Tracker

_LAZY = {"Config": ("cemslam.config", "Config"), "load_config": ("cemslam.config", "load_config"),
         "open_sequence": ("cemslam.io.layouts", "open_sequence"), "Tracker": ("cemslam.slam.tracker", "Tracker"),
         "RunResult": ("cemslam.slam.pipeline", "RunResult")}


def run(sequence: str | Path, out: str | Path, config: Config | None = None, **kwargs: Any) -> RunResult:
    """Run the whole pipeline on ``sequence`` (any input `open_sequence` reads) into ``out``
    (`cemslam.slam.pipeline.run_sequence`; ``kwargs``: ``progress``, ``map_path``, ``observer``). ``config``:
    the defaults when None (`load_config` for a file and overrides)."""
    from cemslam.config import load_config
    from cemslam.slam.pipeline import run_sequence

    return run_sequence(sequence, out, config if config is not None else load_config(None, []), **kwargs)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'cemslam' has no attribute {name!r}")
