"""Top-view trajectory figures drawn with OpenCV: the quick look every run writes (``trajectory.png``).

Importing matplotlib takes about a second, longer than tracking a short sequence does; this draws the same kind of
figure (an equal-scale top view with a grid, ticks in metres, a legend and a title) in milliseconds with OpenCV,
which the run has loaded anyway. Figures that compare several runs (`cemslam.evaluation.compare_plots`) still use
matplotlib (`cemslam.evaluation.plots`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

__all__ = ["COLOURS", "draw_top_view", "nice_ticks"]

COLOURS: dict[str, tuple[int, int, int]] = {
    "tab:blue": (31, 119, 180), "tab:orange": (255, 127, 14), "tab:green": (44, 160, 44), "tab:red": (214, 39, 40),
    "tab:purple": (148, 103, 189), "tab:brown": (140, 86, 75), "tab:pink": (227, 119, 194),
    "tab:gray": (127, 127, 127), "tab:olive": (188, 189, 34), "tab:cyan": (23, 190, 207), "black": (0, 0, 0),
}
"""RGB of the colour names a series may use (matplotlib's ``tab10`` names and ``black``)."""

_CYCLE = [c for c in COLOURS if c.startswith("tab:")]
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT = (40, 40, 40)  # RGB
_GRID = (225, 225, 225)
_DPI = 110  # line widths are given in points, as for matplotlib at this resolution


def nice_ticks(lo: float, hi: float, max_ticks: int = 8) -> np.ndarray:
    """Round tick positions (steps of 1, 2 or 5 times a power of ten) inside ``[lo, hi]``, at most ``max_ticks``.

    Raises:
        ValueError: ``lo`` or ``hi`` is not finite, ``hi <= lo`` or ``max_ticks < 2``.
    """
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo or max_ticks < 2:
        raise ValueError(f"need finite lo < hi and max_ticks >= 2, got {lo}, {hi}, {max_ticks}")
    raw = (hi - lo) / (max_ticks - 1)
    base = 10.0 ** math.floor(math.log10(raw))
    step = next(m * base for m in (1.0, 2.0, 5.0, 10.0) if m * base >= raw * (1 - 1e-9))
    first = math.ceil(lo / step - 1e-9) * step
    n = int(math.floor((hi - first) / step + 1e-9)) + 1
    return first + step * np.arange(n)


def _label(value: float, step: float) -> str:
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    text = f"{value:.{decimals}f}"
    return "0" if float(text) == 0 else text


def _text_size(text: str, scale: float) -> tuple[int, int]:
    (w, h), _ = cv2.getTextSize(text, _FONT, scale, 1)
    return w, h


def _put(img: np.ndarray, text: str, x: int, y: int, scale: float, colour: tuple[int, int, int] = _TEXT) -> None:
    """Text with its baseline's left end at ``(x, y)`` (``img`` is BGR, ``colour`` RGB)."""
    cv2.putText(img, text, (x, y), _FONT, scale, colour[::-1], 1, cv2.LINE_AA)


def draw_top_view(path: Path, series: Sequence[tuple[str, np.ndarray, str | None, float]], axes: Sequence[int],
                  title: str, size: tuple[int, int] = (715, 660)) -> None:
    """Write a top-view figure (PNG at ``path``) of several position series on two axes, equal scale.

    The same arguments as `cemslam.evaluation.plots.save_top_view`; the series are drawn in order (the last on top),
    non-finite positions break a line.

    Args:
        series: ``(label, xyz, colour, line width in points)``; ``xyz`` (N, 3) metres; ``colour`` a name of
            `COLOURS`, or None for the next unused ``tab10`` colour; a label starting with ``_`` stays out of the
            legend.
        axes: the two axes to draw (0 = x, 1 = y, 2 = z), horizontal first.
        title: the figure title.
        size: ``(width, height)`` of the image, pixels.

    Raises:
        ValueError: bad ``axes``, a series that is not (N, 3), an unknown colour, or no finite position at all.
        OSError: the PNG could not be written.
    """
    if len(axes) != 2 or any(a not in (0, 1, 2) for a in axes) or axes[0] == axes[1]:
        raise ValueError(f"axes must be two different axes of 0, 1, 2, got {list(axes)}")
    pts, colours = [], []
    cycle = iter(c for c in _CYCLE if c not in {s[2] for s in series})
    for label, xyz, colour, _ in series:
        p = np.asarray(xyz, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"series {label!r}: positions must be (N, 3), got shape {p.shape}")
        name = colour if colour is not None else next(cycle, "black")
        if name not in COLOURS:
            raise ValueError(f"series {label!r}: unknown colour {name!r} (known: {', '.join(COLOURS)})")
        pts.append(p[:, list(axes)])
        colours.append(COLOURS[name])
    finite = np.concatenate([p[np.all(np.isfinite(p), axis=1)] for p in pts]) if pts else np.zeros((0, 2))
    if finite.shape[0] == 0:
        raise ValueError("nothing to draw: no series has a finite position")

    width, height = size
    left, right, top, bottom = 78, 18, 40, 52
    pw, ph = width - left - right, height - top - bottom
    lo, hi = finite.min(axis=0), finite.max(axis=0)
    span = np.maximum((hi - lo) * 1.08, 0.1)  # 4 % padding on each side; at least 10 cm shown
    scale = min(pw / span[0], ph / span[1])  # pixels per metre, the same on both axes
    centre = 0.5 * (lo + hi)
    x0, y0 = centre[0] - 0.5 * pw / scale, centre[1] - 0.5 * ph / scale

    def to_px(p: np.ndarray) -> np.ndarray:
        return np.stack([left + (p[:, 0] - x0) * scale, top + ph - (p[:, 1] - y0) * scale], axis=1)

    img = np.full((height, width, 3), 255, np.uint8)
    names = "xyz"
    for k, (a, b) in enumerate(((x0, x0 + pw / scale), (y0, y0 + ph / scale))):
        ticks = nice_ticks(a, b)
        step = float(ticks[1] - ticks[0]) if ticks.size > 1 else 1.0
        for t in ticks:
            text = _label(float(t), step)
            tw, th = _text_size(text, 0.4)
            if k == 0:
                u = int(round(left + (t - x0) * scale))
                cv2.line(img, (u, top), (u, top + ph), _GRID[::-1], 1)
                cv2.line(img, (u, top + ph), (u, top + ph + 4), _TEXT[::-1], 1)
                _put(img, text, u - tw // 2, top + ph + 8 + th, 0.4)
            else:
                v = int(round(top + ph - (t - y0) * scale))
                cv2.line(img, (left, v), (left + pw, v), _GRID[::-1], 1)
                cv2.line(img, (left - 4, v), (left, v), _TEXT[::-1], 1)
                _put(img, text, left - 8 - tw, v + th // 2, 0.4)
    for p, colour, (_, _, _, lw) in zip(pts, colours, series, strict=True):
        q = to_px(p)
        ok = np.all(np.isfinite(q), axis=1)
        thickness = max(1, int(round(lw * _DPI / 72)))
        # One polyline per run of finite positions (fixed point, 4 fractional bits, for sub-pixel placement).
        breaks = np.flatnonzero(np.diff(ok.astype(np.int8)) != 0) + 1
        for run in np.split(np.arange(len(q)), breaks):
            if run.size and ok[run[0]]:
                line = np.round(q[run] * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(img, [line], False, colour[::-1], thickness, cv2.LINE_AA, shift=4)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), _TEXT[::-1], 1)

    # Legend: in the corner of the axes that hides the fewest drawn pixels (labels starting with "_" are left out).
    rows = [(label, colour) for (label, *_), colour in zip(series, colours, strict=True) if not label.startswith("_")]
    if rows:
        th = _text_size("Ag", 0.45)[1]
        box_w = 44 + max(_text_size(label, 0.45)[0] for label, _ in rows)
        box_h = 10 + len(rows) * (th + 10)
        drawn = np.any(img != 255, axis=2)
        corners = [(left + 10, top + 10), (left + pw - 10 - box_w, top + 10), (left + 10, top + ph - 10 - box_h),
                   (left + pw - 10 - box_w, top + ph - 10 - box_h)]
        bx, by = min(corners, key=lambda c: int(np.count_nonzero(
            drawn[max(c[1], 0): c[1] + box_h + 1, max(c[0], 0): c[0] + box_w + 1])))
        cv2.rectangle(img, (bx, by), (bx + box_w, by + box_h), (255, 255, 255), -1)
        cv2.rectangle(img, (bx, by), (bx + box_w, by + box_h), (200, 200, 200), 1)
        for k, (label, colour) in enumerate(rows):
            y = by + 8 + k * (th + 10) + th
            cv2.line(img, (bx + 8, y - th // 2), (bx + 32, y - th // 2), colour[::-1], 2, cv2.LINE_AA)
            _put(img, label, bx + 38, y, 0.45)

    # Title and axis labels.
    tw, th = _text_size(title, 0.55)
    _put(img, title, max(2, (width - tw) // 2), top - 14, 0.55)
    xlabel, ylabel = f"{names[axes[0]]} [m]", f"{names[axes[1]]} [m]"
    tw, _ = _text_size(xlabel, 0.45)
    _put(img, xlabel, left + (pw - tw) // 2, height - 10, 0.45)
    tw, th = _text_size(ylabel, 0.45)
    strip = np.full((th + 8, tw + 4, 3), 255, np.uint8)
    _put(strip, ylabel, 2, th + 2, 0.45)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    v = top + (ph - strip.shape[0]) // 2
    img[v: v + strip.shape[0], 6: 6 + strip.shape[1]] = strip

    ok, data = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: could not encode the figure as PNG")
    Path(path).write_bytes(data.tobytes())
