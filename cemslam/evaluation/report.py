"""Run reports: ``report.json``, ``report.md`` and the top-view ``trajectory.png``."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from cemslam.evaluation.metrics import format_metrics_table
from cemslam.evaluation.plots import top_view_axes
from cemslam.evaluation.raster_plot import draw_top_view
from cemslam.geometry.trajectory import Trajectory

log = logging.getLogger(__name__)


def write_json(path: Path, report: dict[str, Any]) -> None:
    """Write ``report`` as indented JSON (numpy scalars converted)."""

    def default(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"not JSON serialisable: {type(o)}")

    with path.open("w", encoding="utf-8") as f:  # (streamed: a long run's report is not built as one string first)
        json.dump(report, f, indent=2, default=default)
        f.write("\n")


def markdown_report(report: dict[str, Any]) -> str:
    """A human-readable summary of a run's ``report`` dict."""
    lines = [f"# cemslam run: {report['sequence']}", ""]
    t = report["timing"]
    lines += [
        f"- frames: {report['n_frames']} ({report['keyframes']} keyframes)",
        f"- speed: {t['fps']:.2f} frames/s over the whole run ({t['total_s']:.1f} s; "
        f"front end {t['frontend_s']:.1f} s, back end {t['backend_s']:.2f} s)",
        f"- front end: {report['frontend']['name']}, tracking failures {report['frontend']['failures']}, "
        f"mean inlier ratio {report['frontend']['mean_inlier_ratio']:.3f}"
        + (f", {n} pairs fitted on the background behind moving objects"
           if (n := report["frontend"].get("background_fits", 0)) else "")
        + _moving_objects(report["frontend"]),
        f"- pose graph: {report['backend']['n_poses']} poses, factors {report['backend']['n_factors']}, "
        f"error {report['backend']['initial_error']:.4g} -> {report['backend']['final_error']:.4g} "
        f"in {report['backend']['iterations']} iterations"
        + (f"; online ISAM2 rebuilt over its {inc['window']}-keyframe window {inc['restarts']} times, "
           f"{inc['full_solves']} of them after a full solve for a loop behind it "
           f"({inc.get('full_solve_s', 0.0):.2f} s, the longest {inc.get('full_solve_max_s', 0.0):.3f} s)"
           if (inc := report["backend"].get("incremental") or {}).get("restarts") else ""),
        _marginals_line(report.get("keyframe_marginals") or []),
        _gaps_lines(report.get("tracking_gaps") or []),
        _skipped_lines(report.get("skipped_frames") or []),
        _repeated_line(report.get("repeated_frames") or {}),
        _model_line(report.get("model") or {}),
        _calibration_line((report["backend"].get("gating") or {}).get("calibration") or {}),
        _distortion_line(report.get("lens_distortion") or {}),
        *_input_check_lines(report.get("input_checks") or []),
        f"- loop closures: {len(report.get('loop_closures', []))}"
        + "".join(f"\n  - keyframe {c['i']} <-> {c['j']}: {c['n_inliers']} inliers, "
                  f"{c['rms_reproj_px']:.2f} px rms" for c in report.get("loop_closures", [])),
        "",
    ]
    metrics = report.get("metrics")
    if metrics:
        align = metrics["raw"]["ate"]["align"]
        lines += [
            f"## Accuracy against ground truth (ATE alignment: {align}; RPE per frame and per 1 s)",
            "",
            format_metrics_table(metrics),
            "",
        ]
    elif report.get("metrics_error"):
        lines += [f"No accuracy metrics: {report['metrics_error']}", ""]
    else:
        lines += ["No ground truth (groundtruth.txt) in the sequence: no accuracy metrics.", ""]
    lines += ["## Files", ""] + [f"- `{name}`: {desc}" for name, desc in report["files"].items()] + [""]
    return "\n".join(lines)


def _input_check_lines(checks: list[dict[str, Any]]) -> list[str]:
    """One line listing the failed input checks, or none when every check passed."""
    failed = [c for c in checks if not c.get("ok", True)]
    if not failed:
        return []
    return [f"- input checks: {len(failed)} warnings (the input reads fine but looks wrong)"
            + "".join(f"\n  - {c['check']}: {c['message']}" for c in failed)]


def _gaps_lines(gaps: list[dict[str, Any]]) -> str:
    if not gaps:
        return "- tracking gaps: none"
    n = sum(g["n_frames"] for g in gaps)
    return f"- tracking gaps: {len(gaps)} ({n} frames bridged by a weak motion-model factor)" + "".join(
        f"\n  - frames {g['first_frame']}-{g['last_frame']} ({g['start_s']:.3f}-{g['end_s']:.3f} s, "
        f"{g['bridge'].replace('_', ' ')}): {g['reason']}" for g in gaps)


def _skipped_lines(skipped: list[dict[str, Any]]) -> str:
    if not skipped:
        return "- skipped frames: none"
    shown = skipped[:20]
    more = f"\n  - ... {len(skipped) - len(shown)} more in report.json" if len(skipped) > len(shown) else ""
    return f"- skipped frames: {len(skipped)} (unusable images; no pose)" + "".join(
        f"\n  - {s['reason']}" for s in shown) + more


def _repeated_line(repeated: dict[str, Any]) -> str:
    if not repeated.get("n"):
        return "- repeated frames: none"
    return (f"- repeated frames: {repeated['n']} (colour {repeated['colour']}, depth {repeated['depth']}, both "
            f"{repeated['colour+depth']}; re-sent images: not tracked, poses interpolated at their depth's time)")


def _model_line(model: dict[str, Any]) -> str:
    if not model.get("enabled"):
        return "- keyframe model: off" + (f" ({model['skipped']})" if model.get("skipped") else "")
    def counts(reasons: dict[str, int]) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) or "none"

    every = (f"; every frame: {model['frames_aligned']} aligned, rejected: {counts(model.get('frames_rejected', {}))}"
             if model.get("every_frame") else "")
    return (f"- keyframe model ({model['voxel_m'] * 100:.1f} cm TSDF): {model['alignments']} keyframes aligned, "
            f"rejected: {counts(model.get('rejected', {}))}; {model['blocks']} blocks "
            f"({model['block_bytes'] / 2**20:.0f} MiB), {model['restarts']} restarts{every}")


def _calibration_line(calibration: dict[str, Any]) -> str:
    """One line: each calibrated factor kind's covariance scale (``backend.gating.calibration``)."""
    if not calibration:
        return "- covariance calibration: off"
    parts = [f"{kind} x{c['scale']:.1f} ({c['n']} factors" + (f", disagreement ratio {c['ratio']:.3f})"
                                                              if c.get("ratio") is not None else ", pooled)")
             for kind, c in sorted(calibration.items())]
    return "- covariance calibration: " + "; ".join(parts)


def _distortion_line(distortion: dict[str, Any]) -> str:
    if not distortion.get("undistorted"):
        return "- lens distortion: none (images used as read)"
    return "- lens distortion: images undistorted with " + ", ".join(
        f"{k} = {v:g}" for k, v in distortion["coefficients"].items())


def _marginals_line(marginals: list[dict[str, Any]]) -> str:
    if not marginals:
        return "- keyframe marginals: not computed"
    worst = max(marginals, key=lambda m: float(np.linalg.norm(m["sigma_trans_m"])))
    return (f"- keyframe marginals ({len(marginals)} keyframes, full list in report.json): largest position "
            f"sigma {float(np.linalg.norm(worst['sigma_trans_m'])):.4f} m at frame {worst['frame']}")


def plot_top_view(
    path: Path, raw: Trajectory, optimized: Trajectory, gt: Trajectory | None, T_gt_est: np.ndarray | None
) -> None:
    """Top view of raw, optimized and (if given) ground-truth positions (drawn with OpenCV: no matplotlib import).

    Args:
        T_gt_est: (4, 4) alignment (from ATE) applied to both estimates so they overlay the ground truth.
    """
    def xyz(tr: Trajectory) -> np.ndarray:
        p = tr.positions_xyz
        if T_gt_est is not None:
            p = p @ T_gt_est[:3, :3].T + T_gt_est[:3, 3]
        return p

    estimates: list[tuple[str, np.ndarray, str | None, float]] = [
        ("raw (front end)", xyz(raw), "tab:orange", 1.1), ("optimized", xyz(optimized), "tab:blue", 1.1)]
    # Top view: drop the axis along which the reference moves least (usually the vertical one).
    axes = top_view_axes(estimates[1][1])
    series = []
    if gt is not None:
        # Only the part of the ground truth that the run covers.
        span = (gt.timestamps_s >= raw.timestamps_s[0] - 0.05) & (gt.timestamps_s <= raw.timestamps_s[-1] + 0.05)
        g = gt.positions_xyz[span] if span.sum() >= 2 else gt.positions_xyz
        series.append(("ground truth", g, "black", 1.4))
    draw_top_view(path, [*series, *estimates], axes,
                  "Top view" + (" (estimates aligned to ground truth)" if T_gt_est is not None else ""))


def _moving_objects(frontend: dict[str, Any]) -> str:
    """The front-end line's note on moving-object masks (``cemnet2``): how many pairs left one out, how many dropped."""
    kept, dropped = frontend.get("moving_masks", 0), frontend.get("moving_masks_dropped", 0)
    if not kept and not dropped:
        return ""
    return f", moving objects left out of {kept} pairs ({dropped} gated masks dropped: they did not move the estimate)"
