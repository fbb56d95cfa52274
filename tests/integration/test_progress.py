"""The progress bar of `run_sequence` reaches the sequence's frame count even when frames are skipped."""

from __future__ import annotations

import shutil
from pathlib import Path

from cemslam.config import load_config
from cemslam.slam.pipeline import run_sequence


class _Bar:
    def __init__(self, total: int) -> None:
        self.total, self.steps, self.closed = total, [], False

    def update(self, n: int) -> None:
        self.steps.append(n)

    def close(self) -> None:
        self.closed = True


def test_progress_counts_skipped_frames(sample_dir: Path, tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    shutil.copytree(sample_dir, seq)
    rgb = sorted((seq / "rgb").iterdir())[5]
    rgb.write_bytes(rgb.read_bytes()[: len(rgb.read_bytes()) // 2])  # truncated JPEG: skipped with a warning
    bars: list[_Bar] = []

    def progress(total: int) -> _Bar:
        bars.append(_Bar(total))
        return bars[-1]

    cfg = load_config(None, ["output.plot=false", "dataset.max_frames=12", "model.enabled=false"])
    res = run_sequence(seq, tmp_path / "out", cfg, progress=progress)
    (bar,) = bars
    assert len(res.report["skipped_frames"]) == 1 and res.report["n_frames"] == 11
    assert bar.closed and all(n >= 1 for n in bar.steps)
    assert sum(bar.steps) == bar.total == 12  # the skipped frame advanced the bar too
    assert 2 in bar.steps  # the frame after the skipped one moved it by two
