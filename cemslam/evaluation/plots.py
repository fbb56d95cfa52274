"""Figures: the one place that sets up matplotlib (headless, imported only when something is drawn)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

import numpy as np


def pyplot() -> ModuleType:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (no display needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def top_view_axes(xyz: np.ndarray) -> list[int]:
    """The two axes (of x, y, z) along which the (N, 3) positions ``xyz`` (metres) spread most, largest first.

    Raises:
        ValueError: ``xyz`` is not (N, 3) with N >= 1.
    """
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"xyz must be (N, 3) with N >= 1, got shape {p.shape}")
    return [int(a) for a in np.argsort(np.ptp(p, axis=0), kind="stable")[::-1][:2]]


def save_top_view(path: Path, series: Sequence[tuple[str, np.ndarray, str | None, float]], axes: Sequence[int],
                  title: str) -> None:
    """Write a top-view figure (PNG at ``path``) of several position series on two axes, equal scale.

    Args:
        series: ``(label, xyz, colour or None for the next default one, line width)``; ``xyz`` (N, 3) metres.
        axes: the two axes to draw (0 = x, 1 = y, 2 = z), e.g. from `top_view_axes`.
        title: the figure title.
    """
    plt = pyplot()
    names = "xyz"
    fig, ax = plt.subplots(figsize=(6.5, 6.0), dpi=110)
    for label, p, color, lw in series:
        ax.plot(p[:, axes[0]], p[:, axes[1]], color=color, lw=lw, label=label)
    ax.set_xlabel(f"{names[axes[0]]} [m]")
    ax.set_ylabel(f"{names[axes[1]]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
