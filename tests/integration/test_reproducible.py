"""Same input, same trajectory: two runs of a sequence with the default configuration (keyframe model and loop
closures on) write byte-identical trajectories. Open3D's ray cast and ICP are not repeatable by themselves; the
keyframe model makes them so (`cemslam.backend.model_tracking`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cemslam.config import load_config
from cemslam.slam.pipeline import run_sequence

FILES = ("trajectory_raw.tum", "trajectory_optimized.tum")


def _run_twice(seq: Path, tmp_path: Path, overrides: list[str]) -> list[dict[str, bytes]]:
    outs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        result = run_sequence(seq, out, load_config(overrides=overrides))
        assert result.report["model"]["enabled"], "the keyframe model must be on for this test to mean anything"
        outs.append({name: (out / name).read_bytes() for name in FILES})
    return outs


def test_sample_twice_gives_identical_trajectories(sample_dir: Path, tmp_path: Path) -> None:
    first, second = _run_twice(sample_dir, tmp_path, [])
    assert first == second


@pytest.mark.needs_data("7scenes_seq_a")
def test_real_excerpt_twice_gives_identical_trajectories(shared_data: Path, tmp_path: Path) -> None:
    """120 real frames at the default 320-pixel working width: keyframes are aligned to the model."""
    first, second = _run_twice(shared_data / "7scenes_seq_a", tmp_path, ["dataset.max_frames=120"])
    assert first == second
