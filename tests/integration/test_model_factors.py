"""The pipeline adds keyframe-to-model factors (`cemslam.backend.model_tracking`) only when the model is on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cemslam.config import load_config
from cemslam.slam.pipeline import run_sequence

BASE = ["output.plot=false", "dataset.max_frames=30"]


@pytest.mark.parametrize("enabled", [True, False])
def test_model_factors_in_report(sample_dir: Path, tmp_path: Path, enabled: bool) -> None:
    cfg = load_config(None, [*BASE, f"model.enabled={str(enabled).lower()}"])
    result = run_sequence(sample_dir, tmp_path / "out", cfg)
    counts = result.report["backend"]["n_factors"]
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["backend"]["n_factors"] == counts
    assert counts["odometry"] == 29  # 30 frames either way
    if enabled:  # one model factor per keyframe after the first that the model accepts; at most one per frame
        assert 0 < counts.get("model", 0) < 30
    else:
        assert counts.get("model", 0) == 0


def test_model_skipped_below_min_width(sample_dir: Path, tmp_path: Path) -> None:
    """At a working width under ``model.min_width`` the run goes on without the model and the report says why."""
    cfg = load_config(None, [*BASE, "frontend.max_width=160"])
    result = run_sequence(sample_dir, tmp_path / "out", cfg)
    assert result.report["backend"]["n_factors"].get("model", 0) == 0
    assert result.report["model"]["enabled"] is False and "min_width" in result.report["model"]["skipped"]
    assert "keyframe model: off (working width 160" in (tmp_path / "out" / "report.md").read_text()
    # (at 160x120 the sample's alignments see less than the default model.min_fitness of each view)
    cfg = load_config(None, [*BASE, "frontend.max_width=160", "model.min_width=0", "model.min_fitness=0.3"])
    assert run_sequence(sample_dir, tmp_path / "out2", cfg).report["backend"]["n_factors"].get("model", 0) > 0


def test_every_frame_adds_model_factors_for_frames_between_keyframes(sample_dir: Path, tmp_path: Path) -> None:
    """``model.every_frame``: frames between keyframes get model factors too, counted in the report."""
    base = run_sequence(sample_dir, tmp_path / "a", load_config(None, BASE)).report
    cfg = load_config(None, [*BASE, "model.every_frame=true"])
    r = run_sequence(sample_dir, tmp_path / "b", cfg).report
    n_model = r["backend"]["n_factors"].get("model", 0)
    assert r["model"]["every_frame"] is True and r["model"]["frames_aligned"] > 0
    assert n_model == base["backend"]["n_factors"]["model"] + r["model"]["frames_aligned"]
    assert n_model < 30  # at most one per frame
    assert r["metrics"]["optimized"]["ate"]["rmse"] < 0.01
    assert "every frame:" in (tmp_path / "b" / "report.md").read_text()
