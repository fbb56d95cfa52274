"""The Python API: `cemslam.run`, `cemslam.open_sequence`, `cemslam.Tracker`, and the README's example."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cemslam
from cemslam.geometry.trajectory import read_tum

REPO = Path(__file__).resolve().parents[2]


def test_names_are_lazy_and_known() -> None:
    assert cemslam.Tracker.__name__ == "Tracker" and callable(cemslam.open_sequence)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = cemslam.nope  # type: ignore[attr-defined]
    out = subprocess.run([sys.executable, "-c", "import cemslam, sys; print('numpy' in sys.modules)"],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"  # (import cemslam stays light)


def test_tracker_frame_by_frame_gives_the_run_s_raw_chain(copy_sample: object, tmp_path: Path) -> None:
    seq_dir = copy_sample(tmp_path / "seq", 10)  # type: ignore[operator]
    config = cemslam.load_config(None, ["output.plot=false", "runtime.model_process=false"])
    result = cemslam.run(seq_dir, tmp_path / "out", config)
    tracker = cemslam.Tracker(config)
    online = []
    for frame in cemslam.open_sequence(seq_dir).frames():
        tracker.add_frame(frame.rgb, frame.depth_m, frame.intrinsics.as_array(), frame.timestamp_s)
        online.append(tracker.T_world_cam_est[-1])
    assert len(online) == 10
    raw = read_tum(tmp_path / "out" / "trajectory_raw.tum")
    np.testing.assert_allclose(np.array([tracker.T_world_cam_raw[k] for k in range(10)]), raw.T_world_cam,
                               atol=1e-9)
    opt = tracker.finish()
    assert opt[9].shape == (4, 4) and opt.dense(10).shape == (10, 4, 4)
    assert result.report["n_frames"] == 10


def test_the_readme_example_runs(tmp_path: Path) -> None:
    text = (REPO / "README.md").read_text()
    block = re.search(r"## Python API.*?```python\n(.*?)```", text, re.S)
    assert block is not None
    code = block.group(1).replace('"out/api_run"', repr(str(tmp_path / "api_run")))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert float(out.stdout.strip().splitlines()[-1]) < 0.01  # (the sample's optimized ATE, metres)
