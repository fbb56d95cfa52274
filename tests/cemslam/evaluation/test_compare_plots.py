"""Tests for cemslam.evaluation.compare_plots: both figures are written as non-empty PNG files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cemslam.evaluation.compare_plots import ERROR_PLOT, TOP_VIEW_PLOT, write_comparison_plots
from cemslam.evaluation.metrics import ate
from cemslam.evaluation.plots import top_view_axes
from cemslam.geometry.lie import make_T, so3_exp
from cemslam.geometry.trajectory import Trajectory

_PNG = b"\x89PNG\r\n\x1a\n"


def _line(n: int, offset: float) -> Trajectory:
    k = np.arange(n)
    poses = np.stack([make_T(so3_exp([0.0, 0.0, 0.05 * i]), [np.cos(0.1 * i), 2 * np.sin(0.1 * i), offset * i])
                      for i in k])
    return Trajectory(k / 10.0, poses)


def test_writes_both_pngs(tmp_path: Path) -> None:
    gt = _line(40, 0.0)
    ests = {"a": _line(40, 0.001), "b/run": _line(40, 0.004)}
    ates = {name: ate(t, gt, "se3") for name, t in ests.items()}
    paths = write_comparison_plots(tmp_path / "plots", gt, ests, ates)
    assert [p.name for p in paths] == [ERROR_PLOT, TOP_VIEW_PLOT]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == _PNG and len(data) > 5000, p
    write_comparison_plots(tmp_path / "frames", gt, ests, ates, seconds=False)
    assert (tmp_path / "frames" / ERROR_PLOT).stat().st_size > 5000


def test_top_view_axes() -> None:
    xyz = np.array([[0.0, 0.0, 0.0], [1.0, -3.0, 0.1], [2.0, 1.0, 0.0]])
    assert top_view_axes(xyz) == [1, 0]
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        top_view_axes(xyz[:, :2])
