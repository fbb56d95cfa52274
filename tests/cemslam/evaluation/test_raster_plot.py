"""The OpenCV top-view figure: ticks, geometry (equal scale, y up), colours, broken lines, errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.evaluation.raster_plot import COLOURS, draw_top_view, nice_ticks


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None
    return img[..., ::-1]


def _pixels_of(img: np.ndarray, name: str, tol: int = 12) -> np.ndarray:
    """(M, 2) ``(u, v)`` of the pixels within ``tol`` of the colour ``name``."""
    near = np.all(np.abs(img.astype(int) - np.array(COLOURS[name])) <= tol, axis=2)
    v, u = np.nonzero(near)
    return np.stack([u, v], axis=1)


def test_nice_ticks() -> None:
    np.testing.assert_allclose(nice_ticks(-0.93, 0.87), [-0.5, 0.0, 0.5])
    np.testing.assert_allclose(nice_ticks(0.0, 1.0, 11), np.linspace(0.0, 1.0, 11), atol=1e-12)
    np.testing.assert_allclose(nice_ticks(12.0, 13.0, 3), [12.0, 12.5, 13.0])
    t = nice_ticks(-3.7, 41.2)
    assert 2 <= t.size <= 8 and t[0] >= -3.7 and t[-1] <= 41.2
    with pytest.raises(ValueError, match="lo < hi"):
        nice_ticks(1.0, 1.0)


def test_square_is_drawn_square_with_y_up(tmp_path: Path) -> None:
    """A 1 m x 0.5 m rectangle (in x, z) comes out with a 2:1 pixel aspect; z grows upwards in the image."""
    corners = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.0]])
    path = tmp_path / "rect.png"
    draw_top_view(path, [("_rect", corners, "tab:red", 1.0)], [0, 2], "rectangle")
    img = _read_rgb(path)
    assert img.shape == (660, 715, 3)
    px = _pixels_of(img, "tab:red")
    w, h = np.ptp(px[:, 0]), np.ptp(px[:, 1])
    assert w / h == pytest.approx(2.0, rel=0.03)
    # z grows upwards: a short segment at z = 0.5 is drawn above one at z = 0, and x grows to the right.
    low = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    high = np.array([[0.9, 0.0, 0.5], [1.0, 0.0, 0.5]])
    draw_top_view(tmp_path / "seg.png", [("_frame", corners, "black", 1.0), ("_low", low, "tab:blue", 3.0),
                                         ("_high", high, "tab:green", 3.0)], [0, 2], "t")
    img = _read_rgb(tmp_path / "seg.png")
    blue, green = _pixels_of(img, "tab:blue"), _pixels_of(img, "tab:green")
    assert green[:, 1].mean() < blue[:, 1].mean() - 100  # (image rows grow downwards)
    assert green[:, 0].mean() > blue[:, 0].mean() + 200


def test_colours_and_legend(tmp_path: Path) -> None:
    t = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], axis=1)
    labels = ["ground truth", "raw", "optimized"]
    styles = [(circle, "black", 1.4), (0.8 * circle, "tab:orange", 1.1), (0.6 * circle, None, 1.1)]
    draw_top_view(tmp_path / "bare.png", [("_" + n, *st) for n, st in zip(labels, styles, strict=True)], [0, 1], "Top")
    draw_top_view(tmp_path / "legend.png", [(n, *st) for n, st in zip(labels, styles, strict=True)], [0, 1], "Top")
    bare, legend = _read_rgb(tmp_path / "bare.png"), _read_rgb(tmp_path / "legend.png")
    orange, default = _pixels_of(bare, "tab:orange"), _pixels_of(bare, "tab:blue")  # None: the first unused tab10 one
    assert len(orange) > 200 and len(default) > 200
    # Concentric circles: the orange one 0.8 / 0.6 times the blue one.
    assert np.ptp(orange[:, 0]) / np.ptp(default[:, 0]) == pytest.approx(0.8 / 0.6, rel=0.05)
    # The legend (a sample line of each colour) goes in a corner, where it hides no circle.
    changed = np.any(bare != legend, axis=2)
    v, u = np.nonzero(changed)
    assert len(u) > 0
    centre = np.array([0.5 * (orange[:, 0].min() + orange[:, 0].max()), 0.5 * (orange[:, 1].min() + orange[:, 1].max())])
    radius = 0.5 * np.ptp(_pixels_of(bare, "black")[:, 0])
    assert np.min(np.hypot(u - centre[0], v - centre[1])) > radius
    for name in ("black", "tab:orange", "tab:blue"):
        assert len(_pixels_of(legend, name)) > len(_pixels_of(bare, name))


def test_non_finite_positions_break_the_line(tmp_path: Path) -> None:
    xyz = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    path = tmp_path / "gap.png"
    draw_top_view(path, [("_gappy", xyz, "tab:green", 1.0)], [0, 1], "gap")
    green = _pixels_of(_read_rgb(path), "tab:green")
    rows = np.unique(green[:, 1])
    assert np.ptp(rows) > 300  # both horizontal segments are drawn ...
    middle = green[(green[:, 1] > rows.min() + 20) & (green[:, 1] < rows.max() - 20)]
    assert len(middle) == 0  # ... and nothing joins them across the missing position


def test_errors(tmp_path: Path) -> None:
    xyz = np.zeros((3, 3))
    with pytest.raises(ValueError, match="axes"):
        draw_top_view(tmp_path / "a.png", [("a", xyz, None, 1.0)], [0, 0], "t")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        draw_top_view(tmp_path / "a.png", [("a", xyz[:, :2], None, 1.0)], [0, 1], "t")
    with pytest.raises(ValueError, match="unknown colour"):
        draw_top_view(tmp_path / "a.png", [("a", xyz, "mauve", 1.0)], [0, 1], "t")
    with pytest.raises(ValueError, match="no series has a finite position"):
        draw_top_view(tmp_path / "a.png", [("a", np.full((2, 3), np.nan), None, 1.0)], [0, 1], "t")
    # A single point is drawn (the 10 cm minimum span keeps the scale finite).
    draw_top_view(tmp_path / "p.png", [("p", xyz[:1], "tab:red", 3.0)], [0, 1], "t")
    assert len(_pixels_of(_read_rgb(tmp_path / "p.png"), "tab:red")) > 0
