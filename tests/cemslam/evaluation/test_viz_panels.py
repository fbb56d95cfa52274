"""The colour code of flows, and the files `write_pair` writes for a hand-made `PairView`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.errors import OutputError
from cemslam.evaluation.viz import FIELDS, WARPS, PairView
from cemslam.evaluation.viz_panels import OVERVIEW, PANEL_NAMES, SUMMARY, color_wheel, flow_to_rgb, make_panels, write_pair


def test_flow_colour_code() -> None:
    flow = np.array([[[0.0, 0.0], [4.0, 0.0], [0.0, 4.0], [-8.0, 0.0], [1.0, 0.0]]], np.float32)
    rgb = flow_to_rgb(flow, 4.0).astype(int)
    assert (rgb[0, 0] == 255).all()  # no motion: white
    assert tuple(rgb[0, 1]) == (255, 0, 0)  # +u at full saturation: red
    assert rgb[0, 2, 0] < 128 and rgb[0, 2, 1] > 200  # +v (down): yellow-green, another hue
    assert tuple(rgb[0, 3]) == (0, 255, 255)  # -u beyond the rim: clipped, cyan
    assert 180 < rgb[0, 4, 1] < 200 and rgb[0, 4, 0] == 255  # a quarter of the rim: pale red
    with pytest.raises(ValueError, match="flow"):
        flow_to_rgb(np.zeros((3, 3)), 1.0)


def test_color_wheel_is_the_legend_of_the_code() -> None:
    w = color_wheel(41)
    assert w.shape == (41, 41, 3)
    assert (w[20, 20] == 255).all()  # centre: zero flow
    assert tuple(w[20, 40]) == tuple(flow_to_rgb(np.array([[[1.0, 0.0]]]), 1.0)[0, 0])  # rim, +u
    assert tuple(w[0, 0]) != tuple(w[20, 20])  # outside the disk: grey


def _view(h: int = 24, w: int = 32) -> PairView:
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    dyn = np.zeros((h, w), bool)
    dyn[5:10, 5:12] = True
    err = rng.random((h, w)).astype(np.float32) * 0.1
    err[0] = np.nan
    flow = np.dstack([np.full((h, w), 3.0), np.zeros((h, w))]).astype(np.float32)
    return PairView((2, 5), "classical", "test layers", rgb, rgb[::-1].copy(), np.ones((h, w), bool), flow,
                    {k: flow * 0.5 for k in FIELDS}, {k: np.zeros(6) for k in FIELDS}, ~dyn, dyn,
                    err, {k: err for k in WARPS}, {r: {k: 0.05 for k in WARPS} for r in ("all", "static", "dynamic")},
                    3.0, frontend_reason="only 3 points")


def test_panels_have_the_working_size(tmp_path: Path) -> None:
    view = _view()
    panels = make_panels(view)
    assert tuple(panels) == PANEL_NAMES
    assert all(p.shape == (24, 32, 3) and p.dtype == np.uint8 for p in panels.values())
    assert (panels["error_flow"][0] == 96).all()  # not evaluated: grey
    files = write_pair(view, tmp_path / "out")
    assert [f.name for f in files] == [f"{n}.png" for n in PANEL_NAMES] + [OVERVIEW, SUMMARY]
    for name in PANEL_NAMES:
        img = cv2.imread(str(tmp_path / "out" / f"{name}.png"))
        assert img is not None and img.shape == (24, 32, 3), name
    assert cv2.imread(str(tmp_path / "out" / OVERVIEW)) is not None
    summary = json.loads((tmp_path / "out" / SUMMARY).read_text())
    assert summary["frames"] == [2, 5] and summary["max_flow_px"] == 3.0
    assert summary["dynamic_fraction"] == pytest.approx(35 / (24 * 32))
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]  # no temporary files left


def test_unwritable_output_is_an_output_error(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="cannot write the viz files"):
        write_pair(_view(), tmp_path / "file" / "out")
