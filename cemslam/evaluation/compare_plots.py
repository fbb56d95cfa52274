"""Figures of a comparison of several estimates (``cemslam eval --plot DIR``): ATE over time and a top view."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cemslam.errors import OutputError
from cemslam.evaluation.metrics import AteResult
from cemslam.evaluation.plots import pyplot, save_top_view, top_view_axes
from cemslam.geometry.trajectory import Trajectory

ERROR_PLOT = "ate_over_time.png"
TOP_VIEW_PLOT = "trajectories_top.png"


def plot_ate_over_time(path: Path, gt: Trajectory, estimates: Mapping[str, Trajectory], ates: Mapping[str, AteResult],
                       seconds: bool = True) -> None:
    """One line per estimate: its ATE position error (metres) at each associated pose over time.

    Args:
        path: PNG to write.
        gt: the ground truth; time is counted from its first timestamp.
        estimates: the estimates by name.
        ates: each estimate's `AteResult` (same names).
        seconds: the timestamps are seconds (else frame numbers; the axis says which).
    """
    plt = pyplot()
    t0 = float(gt.timestamps_s[0])
    fig, ax = plt.subplots(figsize=(8.0, 4.0), dpi=110)
    for name, traj in estimates.items():
        a = ates[name]
        ax.plot(traj.timestamps_s[a.est_indices] - t0, a.errors_m, lw=1.0,
                label=f"{name} (RMSE {a.stats.rmse:.4f} m)")
    ax.set_xlabel("time [s]" if seconds else "frame")
    ax.set_ylabel("ATE position error [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    align = next(iter(ates.values())).align if ates else ""
    ax.set_title(f"ATE over time (alignment {align})")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_top_view_aligned(path: Path, gt: Trajectory, estimates: Mapping[str, Trajectory],
                          ates: Mapping[str, AteResult]) -> None:
    """Top view: the ground truth (the time span the estimates cover) and every estimate aligned onto it with its
    ATE alignment, on the two axes along which that ground truth spreads most.

    Args:
        path: PNG to write.
        gt: the ground truth.
        estimates: the estimates by name.
        ates: each estimate's `AteResult` (its ``T_gt_est_alignment`` is applied).
    """
    # Only the part of the ground truth that the estimates cover (half a pose spacing of margin).
    lo = min(float(t.timestamps_s[0]) for t in estimates.values()) if estimates else -np.inf
    hi = max(float(t.timestamps_s[-1]) for t in estimates.values()) if estimates else np.inf
    margin = 0.5 * float(np.median(np.diff(gt.timestamps_s))) if len(gt) > 1 else 0.0
    span = (gt.timestamps_s >= lo - margin) & (gt.timestamps_s <= hi + margin)
    g = gt.positions_xyz[span] if span.sum() >= 2 else gt.positions_xyz
    series: list[tuple[str, np.ndarray, str | None, float]] = [("ground truth", g, "black", 1.4)]
    for name, traj in estimates.items():
        T = ates[name].T_gt_est_alignment
        series.append((name, traj.positions_xyz @ T[:3, :3].T + T[:3, 3], None, 1.1))
    save_top_view(path, series, top_view_axes(g), "Top view (estimates aligned to ground truth)")


def write_comparison_plots(out_dir: Path, gt: Trajectory, estimates: Mapping[str, Trajectory],
                           ates: Mapping[str, AteResult], seconds: bool = True) -> Sequence[Path]:
    """Write `ERROR_PLOT` and `TOP_VIEW_PLOT` into ``out_dir`` (created if needed); returns their paths.

    Raises:
        OutputError: ``out_dir`` cannot be created.
    """
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create the plot folder {out_dir}: {e}") from e
    paths = [out_dir / ERROR_PLOT, out_dir / TOP_VIEW_PLOT]
    plot_ate_over_time(paths[0], gt, estimates, ates, seconds)
    plot_top_view_aligned(paths[1], gt, estimates, ates)
    return paths
