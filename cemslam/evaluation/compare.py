"""Several estimated trajectories against one ground truth: one table, raw numbers and ratios to the first estimate.

`compare` evaluates every estimate with `cemslam.evaluation.metrics.evaluate` (ATE with the chosen alignment,
RPE per frame and, when the timestamps are seconds, per second) and, optionally, the snippet ATE of
`cemslam.evaluation.snippets`. `format_comparison` renders the result as a markdown table.

JSON structure of `compare` (what ``cemslam eval --ref GT EST ... --json FILE`` writes)::

    {
      "reference": {"path": str, "format": "tum" | "kitti", "n_poses": int},
      "align": "se3" | "sim3" | "none", "max_diff_s": float, "fps": float | null,
      "rpe_per_second": bool,            # false: timestamps are frame numbers (KITTI without --fps)
      "snippets": int | null,            # snippet length, null: not computed
      "notes": [str, ...],               # e.g. why RPE per second is missing
      "summary_keys": {key: label},      # the compared numbers, in table order
      "estimates": [                     # in command-line order; ratios are to the first one
        {"name": str, "path": str, "format": "tum" | "kitti",
         "metrics": {... evaluate() dict ..., "snippet_ate": {... SnippetAteResult.to_dict() ...} | absent},
         "summary": {key: float | null},
         "ratio_to_first": {key: float | null}}      # null: either value missing or the first one is 0
      ]
    }
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from cemslam.errors import TrajectoryError
from cemslam.evaluation.metrics import AlignMode, AteResult, DeltaUnit, ate, evaluate
from cemslam.evaluation.snippets import snippet_ate
from cemslam.geometry.trajectory import Trajectory, TrajectoryFormat, read_trajectory

logger = logging.getLogger(__name__)

_Getter = Callable[[dict[str, Any]], Any]
SUMMARY: tuple[tuple[str, str, int, _Getter], ...] = (
    ("ate_rmse_m", "ATE RMSE (m)", 4, lambda m: m["ate"]["rmse"]),
    ("rpe_frame_trans_m", "RPE/frame trans RMSE (m)", 4, lambda m: m["rpe_per_frame"]["trans_m"]["rmse"]),
    ("rpe_frame_rot_deg", "RPE/frame rot RMSE (deg)", 3, lambda m: m["rpe_per_frame"]["rot_deg"]["rmse"]),
    ("rpe_second_trans_m", "RPE/s trans RMSE (m)", 4, lambda m: m["rpe_per_second"]["trans_m"]["rmse"]),
    ("rpe_second_rot_deg", "RPE/s rot RMSE (deg)", 3, lambda m: m["rpe_per_second"]["rot_deg"]["rmse"]),
    ("snippet_ate_m", "snippet ATE mean (m, SfMLearner)", 4, lambda m: m["snippet_ate"]["sfmlearner"]["mean"]),
    ("snippet_ate_std_m", "snippet ATE std (m, SfMLearner)", 4, lambda m: m["snippet_ate"]["sfmlearner"]["std"]),
)
"""``(key, label, digits, getter)`` of each compared number; the getter reads an estimate's ``metrics``."""


@dataclass
class Estimate:
    """One estimated trajectory to compare.

    Attributes:
        name: its name in the table (see `unique_names`).
        path: the file it was read from.
        fmt: ``"tum"`` or ``"kitti"``.
        trajectory: the poses.
    """

    name: str
    path: Path
    fmt: str
    trajectory: Trajectory


def unique_names(paths: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Short unique names for trajectory files: the file stem, with as many parent folders as it takes to tell
    apart files whose stems repeat (``run_a/trajectory_optimized``), and ``#2``, ``#3``, ... for the same path
    given twice.

    Args:
        paths: the files, in order.

    Returns:
        One name per path, in order.
    """
    parts = [Path(p).with_suffix("").parts or (str(p),) for p in paths]
    names = [pp[-1] for pp in parts]
    depth = 1
    while len(set(names)) < len(names) and depth < max(len(pp) for pp in parts):
        depth += 1
        dup = {n for n in names if names.count(n) > 1}
        names = ["/".join(pp[-depth:]) if n in dup else n for n, pp in zip(names, parts, strict=True)]
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out


@dataclass
class Inputs:
    """The files of a comparison, read (see `read_inputs`).

    Attributes:
        gt: the ground truth.
        gt_fmt: its format.
        estimates: the estimates, named by `unique_names`.
        seconds: the timestamps are seconds (False: KITTI frame numbers, no ``fps``).
        notes: what the comparison cannot report and why.
    """

    gt: Trajectory
    gt_fmt: TrajectoryFormat
    estimates: list[Estimate]
    seconds: bool
    notes: list[str]


def read_inputs(gt_path: str | os.PathLike[str], est_paths: Sequence[str | os.PathLike[str]],
                fmt: TrajectoryFormat | Literal["auto"] = "auto", fps: float | None = None) -> Inputs:
    """Read the ground truth and the estimates (`read_trajectory`) and check that their formats can be compared.

    KITTI files have no timestamps: without ``fps`` their poses pair by index (timestamps = frame numbers)
    and there is no RPE per second; a KITTI file next to a TUM one needs ``fps`` (timestamps ``k / fps``
    seconds, to be associated with the TUM timestamps).

    Args:
        gt_path: the ground-truth file.
        est_paths: the estimate files, at least one.
        fmt: ``"tum"``, ``"kitti"`` or ``"auto"`` (per file).
        fps: frame rate of the KITTI files, Hz, or None.

    Raises:
        ValueError: no estimate, or ``fps`` not positive.
        TrajectoryError: a file is unreadable or malformed, or KITTI and TUM files are mixed without ``fps``.
    """
    if not est_paths:
        raise ValueError("read_inputs needs at least one estimate")
    gt, gt_fmt = read_trajectory(gt_path, fmt, fps)
    estimates = []
    for name, p in zip(unique_names(est_paths), est_paths, strict=True):
        traj, f = read_trajectory(p, fmt, fps)
        estimates.append(Estimate(name, Path(p), f, traj))
    formats = {gt_fmt, *(e.fmt for e in estimates)}
    if formats == {"tum", "kitti"} and fps is None:
        kitti = next(str(p) for p, f in [(gt_path, gt_fmt), *((e.path, e.fmt) for e in estimates)] if f == "kitti")
        raise TrajectoryError(f"{kitti} is a KITTI file (no timestamps) among TUM files: give --fps to time its poses "
                              "(pose k at k / fps seconds, on the TUM files' clock)")
    seconds = "kitti" not in formats or fps is not None
    notes = [] if seconds else ["RPE per second not reported: KITTI poses have no timestamps (give --fps); "
                                "poses pair by index"]
    return Inputs(gt, gt_fmt, estimates, seconds, notes)


def _ratio(value: float | None, first: float | None) -> float | None:
    if value is None or first is None or first == 0:
        return None
    return value / first


def compare(
    gt: Trajectory,
    estimates: Sequence[Estimate],
    *,
    gt_path: str | os.PathLike[str] = "",
    gt_fmt: str = "tum",
    align: AlignMode = "se3",
    delta: float = 1,
    delta_unit: DeltaUnit = "f",
    max_diff_s: float = 0.02,
    per_second: bool = True,
    fps: float | None = None,
    snippets: int | None = None,
    notes: Sequence[str] = (),
) -> tuple[dict[str, Any], dict[str, AteResult]]:
    """Evaluate every estimate against ``gt``.

    Args:
        gt: the ground truth.
        estimates: the estimates, at least one; the first is the reference of the ratios.
        gt_path: the ground truth's file (for the JSON).
        gt_fmt: its format (for the JSON).
        align: ATE alignment.
        delta: extra RPE pair distance (see `evaluate`).
        delta_unit: ``"f"`` or ``"s"``.
        max_diff_s: timestamp association tolerance, seconds.
        per_second: report RPE per second (False when the timestamps are frame numbers).
        fps: the frame rate used for KITTI timestamps (for the JSON), or None.
        snippets: snippet ATE window length, or None for none.
        notes: lines to keep in the result (e.g. why RPE per second is missing).

    Returns:
        ``(result, ates)``: the JSON-serialisable result (structure in the module docstring) and each
        estimate's `AteResult` by name (per-pose errors and alignment, for plots).

    Raises:
        ValueError: no estimate, or names repeat.
        TrajectoryError: an estimate does not associate with the ground truth (see `evaluate`).
    """
    if not estimates:
        raise ValueError("compare needs at least one estimate")
    if len({e.name for e in estimates}) != len(estimates):
        raise ValueError(f"estimate names must be unique, got {[e.name for e in estimates]}")
    entries: list[dict[str, Any]] = []
    ates: dict[str, AteResult] = {}
    for e in estimates:
        metrics = evaluate(e.trajectory, gt, align=align, delta=delta, delta_unit=delta_unit, max_diff_s=max_diff_s,
                           per_second=per_second)
        if snippets is not None:
            metrics["snippet_ate"] = snippet_ate(e.trajectory, gt, snippets, max_diff_s).to_dict()
        ates[e.name] = ate(e.trajectory, gt, align=align, max_diff_s=max_diff_s)
        summary = {}
        for key, _, _, get in SUMMARY:
            try:
                summary[key] = float(get(metrics))
            except (KeyError, TypeError):
                summary[key] = None
        entries.append({"name": e.name, "path": str(e.path), "format": e.fmt, "metrics": metrics, "summary": summary})
    first = entries[0]["summary"]
    for entry in entries:
        entry["ratio_to_first"] = {k: _ratio(v, first[k]) for k, v in entry["summary"].items()}
    result = {
        "reference": {"path": str(gt_path), "format": gt_fmt, "n_poses": len(gt)},
        "align": align,
        "max_diff_s": float(max_diff_s),
        "fps": fps,
        "rpe_per_second": bool(per_second),
        "snippets": snippets,
        "notes": list(notes),
        "summary_keys": {key: label for key, label, _, _ in SUMMARY},
        "estimates": entries,
    }
    return result, ates


def format_comparison(result: dict[str, Any]) -> str:
    """Markdown table of a `compare` result: one row per estimate, each number followed by its ratio to the
    first estimate (``x1.00`` on the first row); columns without any value (no RPE per second, no snippet
    ATE) are left out."""
    entries = result["estimates"]
    columns = [(k, label, d) for k, label, d, _ in SUMMARY if any(e["summary"][k] is not None for e in entries)]
    lines = ["| estimate | matched | " + " | ".join(label for _, label, _ in columns) + " |",
             "|---|---:|" + "---:|" * len(columns)]
    for e in entries:
        cells = []
        for key, _, digits in columns:
            v, r = e["summary"][key], e["ratio_to_first"][key]
            cells.append("n/a" if v is None else f"{v:.{digits}f}" + ("" if r is None else f" (x{r:.2f})"))
        lines.append(f"| {e['name']} | {e['metrics']['n_matched']}/{e['metrics']['n_est']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
