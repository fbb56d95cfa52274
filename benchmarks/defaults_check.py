"""The defaults check: one configuration on every tuning sequence, raw chain against optimized graph.

    python benchmarks/defaults_check.py path/to/7scenes_seq_a path/to/tum_fr1_rpy_dev path/to/bonn_crowd_dev \
        --synthetic out/synth_noisy --out out/defaults_check [--open3d] [--set KEY=VALUE ...]

Runs `cemslam.slam.pipeline.run_sequence` with the default configuration (plus ``--set`` overrides, the same for
every sequence) on each folder. ``--synthetic DIR`` adds a noisy synthetic sequence, rendered into ``DIR`` first
if it is not there (``cemslam synth DIR --frames 150 --depth-noise 0.003 --seed 7``: exact ground truth, 3 mm depth
noise). ``--open3d`` adds Open3D's legacy hybrid odometry, chained, as the peer.

Per sequence it prints raw and optimized ATE (se3-aligned RMSE, metres) and RPE per frame (RMSE, mm and degrees),
the ratios optimized / raw and whether the graph passes (optimized ATE <= raw, RPE <= 1.02x raw). It also scores
every factor the graph received against the ground truth: the normalised squared error (NEES)
``e^T Sigma^-1 e`` of ``e = log(T_meas^-1 T_gt)`` with the factor's own covariance, median per factor kind. For a
calibrated 6-DoF factor the median is that of chi-square(6), 5.35. Writes ``table.md`` and ``results.json``.

Tune/check mode: the sequences a default may be chosen on and the ones it is only checked on, in two tables:

    python benchmarks/defaults_check.py --tune path/to/7scenes_seq_a@0:300 path/to/tum_fr1_rpy_dev \
        path/to/bonn_crowd_dev synth:7 --check path/to/7scenes_seq_a@300:600 path/to/tum_fr1_rpy_dev_b \
        path/to/bonn_crowd_dev_b synth:11 --out out/defaults_check

``PATH@START:END`` runs frames START to END - 1 of a folder on their own; ``synth:SEED`` is a noisy synthetic
sequence rendered into ``OUT/synth_SEED`` (as ``--synthetic``, with that seed). A sequence passes when the optimized
ATE is at most the raw chain's, the per-frame RPE (translation and rotation) at most 1.02x the raw chain's, and
the median NEES of its frame-to-frame edges within 2x of the chi-square(6) median (2.67-10.7). The script exits 1
when a checking sequence fails (a failing tuning sequence is reported, not fatal).
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tables import write_table  # noqa: E402

CHI2_6_MEDIAN = 5.348
MAX_RPE_RATIO = 1.02
KINDS = ("odometry", "keyframe", "model", "loop", "bridge")


class FactorRecorder:
    """Every between-factor a run adds to its pose graph, with the frame timestamps (patched in for one run)."""

    def __init__(self) -> None:
        self.factors: list[tuple[int, int, str, np.ndarray, np.ndarray]] = []
        self.timestamps_s: dict[int, float] = {}

    def __enter__(self) -> FactorRecorder:
        from cemslam.backend.pose_graph import PoseGraph
        from cemslam.slam.tracker import Tracker

        self._orig = PoseGraph.add_between, Tracker.add_prepared
        orig_between, orig_prepared = self._orig
        rec = self

        def add_between(graph: Any, i: int, j: int, T_i_j: np.ndarray, cov_v_omega: np.ndarray, robust: bool = True,
                        kind: str = "odometry") -> None:
            rec.factors.append((int(i), int(j), kind, np.array(T_i_j, dtype=np.float64),
                                np.array(cov_v_omega, dtype=np.float64)))
            orig_between(graph, i, j, T_i_j, cov_v_omega, robust=robust, kind=kind)

        def add_prepared(tracker: Any, cur: Any, flow_from_prev: Any = None) -> None:
            rec.timestamps_s[int(cur.index)] = float(cur.timestamp_s)
            orig_prepared(tracker, cur, flow_from_prev)

        PoseGraph.add_between, Tracker.add_prepared = add_between, add_prepared
        return self

    def __exit__(self, *exc: object) -> None:
        from cemslam.backend.pose_graph import PoseGraph
        from cemslam.slam.tracker import Tracker

        PoseGraph.add_between, Tracker.add_prepared = self._orig


def nees_by_kind(rec: FactorRecorder, gt_path: Path, max_gap_s: float = 0.02) -> dict[str, dict[str, float]]:
    """Median NEES (and count, median translation / rotation error) per factor kind against ``gt_path``."""
    from cemslam.geometry.lie import se3_inv, se3_log
    from cemslam.geometry.trajectory import read_tum

    gt = read_tum(gt_path).sorted_by_time()
    idx = sorted(rec.timestamps_s)
    times = np.array([rec.timestamps_s[k] for k in idx])
    gap = np.abs(gt.timestamps_s[np.clip(np.searchsorted(gt.timestamps_s, times), 0, len(gt) - 1)] - times)
    gap = np.minimum(gap, np.abs(gt.timestamps_s[np.clip(np.searchsorted(gt.timestamps_s, times) - 1, 0,
                                                        len(gt) - 1)] - times))
    T_gt = dict(zip(idx, gt.interpolate(times), strict=True))
    ok = {k for k, g in zip(idx, gap, strict=True) if g <= max_gap_s}
    out: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    for i, j, kind, T_meas, cov in rec.factors:
        if i not in ok or j not in ok:
            continue
        e = se3_log(se3_inv(T_meas) @ se3_inv(T_gt[i]) @ T_gt[j])
        nees = float(e @ np.linalg.solve(cov, e))
        out[kind].append((nees, float(np.linalg.norm(e[:3])), float(np.degrees(np.linalg.norm(e[3:])))))
    res = {}
    for kind, vals in out.items():
        a = np.array(vals)
        res[kind] = {"n": len(a), "median_nees": float(np.median(a[:, 0])), "median_err_mm": 1e3 * float(np.median(a[:, 1])),
                     "median_err_deg": float(np.median(a[:, 2]))}
    return res


def parse_spec(spec: str) -> tuple[Path, int, int]:
    """``PATH`` or ``PATH@START:END`` -> (folder, first frame, frame count (0: to the end))."""
    path, sep, rng = spec.rpartition("@") if "@" in spec else (spec, "", "")
    if not sep:
        return Path(spec), 0, 0
    try:
        start_s, end_s = rng.split(":")
        start, end = int(start_s), int(end_s)
    except ValueError:
        raise SystemExit(f"{spec}: expected PATH@START:END with integer frame indices") from None
    if not 0 <= start < end:
        raise SystemExit(f"{spec}: need 0 <= START < END")
    return Path(path), start, end - start


def spec_name(spec: str) -> str:
    """A short name of a sequence spec for tables and file names (folder name, plus the frame range)."""
    if spec.startswith("synth:"):
        return f"synth_{spec.split(':', 1)[1]}"
    path, start, count = parse_spec(spec)
    return path.name if count == 0 and start == 0 else f"{path.name}@{start}:{start + count}"


def run_one(seq: Path, out: Path, overrides: list[str], factors_path: Path | None = None, start: int = 0,
            count: int = 0, name: str | None = None) -> dict[str, Any]:
    """Default run of ``seq`` (frames ``start`` to ``start + count - 1``; count 0: to the end) into ``out``: the
    report's metrics and the factors' NEES (every factor saved to ``factors_path`` (``.npz``: ``ij``, ``kind``,
    ``T``, ``cov`` [v, omega], ``frames``, ``timestamps_s``), if given)."""
    from cemslam.config import load_config
    from cemslam.slam.pipeline import run_sequence

    frames = [f"dataset.start={start}", f"dataset.max_frames={count}"] if (start or count) else []
    config = load_config(None, frames + list(overrides))
    with FactorRecorder() as rec:
        run_sequence(seq, out, config)
    report = json.loads((out / "report.json").read_text())
    row: dict[str, Any] = {"sequence": name or str(seq)}
    for which in ("raw", "optimized"):
        m = report["metrics"][which]
        row[which] = {"ate_m": m["ate"]["rmse"], "rpe_mm": 1e3 * m["rpe_per_frame"]["trans_m"]["rmse"],
                      "rpe_deg": m["rpe_per_frame"]["rot_deg"]["rmse"]}
    row["nees"] = nees_by_kind(rec, seq / "groundtruth.txt")
    if factors_path is not None:
        idx = sorted(rec.timestamps_s)
        np.savez_compressed(factors_path, ij=np.array([(f[0], f[1]) for f in rec.factors]).reshape(-1, 2),
                            kind=np.array([f[2] for f in rec.factors]), T=np.array([f[3] for f in rec.factors]),
                            cov=np.array([f[4] for f in rec.factors]), frames=np.array(idx),
                            timestamps_s=np.array([rec.timestamps_s[k] for k in idx]))
    row["n_factors"] = report["backend"]["n_factors"]
    row["gating"] = report["backend"].get("gating", {})
    return row


def open3d_row(seq: Path) -> dict[str, float]:
    """Open3D legacy hybrid odometry, chained (`open3d_baseline.open3d_raw`), scored like cemslam's raw chain."""
    from open3d_baseline import open3d_raw

    from cemslam.evaluation.metrics import evaluate
    from cemslam.geometry.trajectory import read_tum

    traj, _ = open3d_raw(seq, 0, 0)
    m = evaluate(traj, read_tum(seq / "groundtruth.txt"))
    return {"ate_m": m["ate"]["rmse"], "rpe_mm": 1e3 * m["rpe_per_frame"]["trans_m"]["rmse"],
            "rpe_deg": m["rpe_per_frame"]["rot_deg"]["rmse"]}


NEES_BAND = (CHI2_6_MEDIAN / 2, 2 * CHI2_6_MEDIAN)
"""The frame-to-frame edges' median NEES must lie within 2x of the chi-square(6) median."""


def graph_passes(row: dict[str, Any]) -> bool:
    """The graph is never worse than the chain: optimized ATE <= raw, per-frame RPE <= 1.02x raw."""
    raw, opt = row["raw"], row["optimized"]
    return bool(opt["ate_m"] <= raw["ate_m"] and opt["rpe_mm"] <= MAX_RPE_RATIO * raw["rpe_mm"]
                and opt["rpe_deg"] <= MAX_RPE_RATIO * raw["rpe_deg"])


def nees_passes(row: dict[str, Any]) -> bool:
    """The frame-to-frame edges are calibrated: their median NEES against ground truth is within `NEES_BAND`."""
    odo = row["nees"].get("odometry")
    return odo is not None and NEES_BAND[0] <= odo["median_nees"] <= NEES_BAND[1]


def passes(row: dict[str, Any]) -> bool:
    """Both bars: `graph_passes` and `nees_passes`."""
    return graph_passes(row) and nees_passes(row)


def table(rows: list[dict[str, Any]]) -> list[str]:
    peer = any("open3d" in r for r in rows)
    head = ("| sequence | raw ATE (m) | optimized ATE (m) | raw RPE (mm, deg) | optimized RPE (mm, deg) | RPE ratio "
            "(trans, rot) | frame-edge NEES | passes |")
    sep = "|---|---:|---:|---:|---:|---:|---:|---|"
    if peer:
        head += " Open3D legacy ATE (m), RPE (mm, deg) |"
        sep += "---:|"
    lines = [head, sep]
    for r in rows:
        raw, opt = r["raw"], r["optimized"]
        odo = r["nees"].get("odometry")
        verdict = "yes" if passes(r) else "NO (" + ", ".join(
            w for w, ok in (("graph", graph_passes(r)), ("NEES", nees_passes(r))) if not ok) + ")"
        line = (f"| {Path(r['sequence']).name} | {raw['ate_m']:.4f} | {opt['ate_m']:.4f} | {raw['rpe_mm']:.2f}, "
                f"{raw['rpe_deg']:.3f} | {opt['rpe_mm']:.2f}, {opt['rpe_deg']:.3f} | "
                f"{opt['rpe_mm'] / raw['rpe_mm']:.3f}, {opt['rpe_deg'] / raw['rpe_deg']:.3f} | "
                + (f"{odo['median_nees']:.2f}" if odo else "") + f" | {verdict} |")
        if peer:
            o = r.get("open3d")
            line += f" {o['ate_m']:.4f}, {o['rpe_mm']:.1f}, {o['rpe_deg']:.3f} |" if o else " |"
        lines.append(line)
    lines += ["", "Median NEES of the factors against ground truth (chi-square(6) median 5.35; n factors):", "",
              "| sequence | " + " | ".join(KINDS) + " |", "|---|" + "---:|" * len(KINDS)]
    for r in rows:
        cells = [f"{r['nees'][k]['median_nees']:.2f} ({r['nees'][k]['n']})" if k in r["nees"] else "" for k in KINDS]
        lines.append(f"| {Path(r['sequence']).name} | " + " | ".join(cells) + " |")
    return lines


def render_synthetic(out: Path, seed: int) -> Path:
    """The noisy synthetic sequence of ``seed`` (150 frames, 3 mm depth noise) in ``out``, rendered if missing."""
    if not (out / "groundtruth.txt").is_file():
        subprocess.run([sys.executable, "-m", "cemslam.cli", "synth", str(out), "--frames", "150",
                        "--depth-noise", "0.003", "--seed", str(seed)], check=True, stdout=subprocess.DEVNULL)
    return out


def run_specs(specs: list[str], out: Path, tmp: Path, overrides: list[str], open3d: bool, label: str
              ) -> list[dict[str, Any]]:
    """`run_one` on every sequence spec (``PATH``, ``PATH@START:END`` or ``synth:SEED``), printing one line each."""
    rows = []
    for k, spec in enumerate(specs):
        name = spec_name(spec)
        if spec.startswith("synth:"):
            seq, start, count = render_synthetic(out / name, int(spec.split(":", 1)[1])), 0, 0
        else:
            seq, start, count = parse_spec(spec)
        row = run_one(seq, tmp / f"{label}{k}_{seq.name}", overrides, out / f"factors_{name}.npz", start, count,
                      name=name)
        row["set"] = label
        if open3d:
            row["open3d"] = open3d_row(seq)
        rows.append(row)
        print(f"{name} ({label}): raw ATE {row['raw']['ate_m']:.4f} m, optimized {row['optimized']['ate_m']:.4f} m"
              f", {'passes' if passes(row) else 'FAILS'}", flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sequences", nargs="*", type=Path, help="TUM RGB-D folders with groundtruth.txt")
    p.add_argument("--synthetic", type=Path, help="noisy synthetic sequence folder (rendered first if missing)")
    p.add_argument("--tune", nargs="+", default=[], metavar="SPEC",
                   help="tuning sequences: PATH, PATH@START:END (frames START..END-1) or synth:SEED")
    p.add_argument("--check", nargs="+", default=[], metavar="SPEC",
                   help="checking sequences (same forms); the script exits 1 when one fails")
    p.add_argument("--out", type=Path, required=True, help="output folder: table.md, results.json, runs/")
    p.add_argument("--open3d", action="store_true", help="add Open3D legacy hybrid odometry as the peer")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting for every run (repeatable)")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.tune or args.check:
        if args.sequences or args.synthetic:
            p.error("give either --tune/--check or plain sequences, not both")
        with tempfile.TemporaryDirectory(dir=args.out) as tmp:
            tune = run_specs(args.tune, args.out, Path(tmp), args.overrides, args.open3d, "tune")
            check = run_specs(args.check, args.out, Path(tmp), args.overrides, args.open3d, "check")
        lines = []
        for title, rows in (("Tuning sequences", tune), ("Checking sequences", check)):
            if rows:
                lines += [f"## {title}", "", *table(rows), ""]
        ok = all(passes(r) for r in check)
        write_table(args.out, lines, {"overrides": args.overrides, "tune": tune, "check": check,
                                      "tune_pass": all(passes(r) for r in tune), "check_pass": ok})
        if not ok:
            print("defaults check: a checking sequence fails", file=sys.stderr)
            sys.exit(1)
        return
    seqs = list(args.sequences)
    if args.synthetic is not None:
        seqs.append(render_synthetic(args.synthetic, 7))
    if not seqs:
        p.error("give at least one sequence, --synthetic, or --tune/--check")
    rows = []
    with tempfile.TemporaryDirectory(dir=args.out) as tmp:
        for k, seq in enumerate(seqs):
            row = run_one(seq, Path(tmp) / f"{k}_{seq.name}", args.overrides, args.out / f"factors_{seq.name}.npz")
            if args.open3d:
                row["open3d"] = open3d_row(seq)
            rows.append(row)
            print(f"{seq.name}: raw ATE {row['raw']['ate_m']:.4f} m, optimized {row['optimized']['ate_m']:.4f} m",
                  flush=True)
    write_table(args.out, table(rows), {"overrides": args.overrides, "rows": rows,
                                        "all_pass": all(passes(r) for r in rows)})


if __name__ == "__main__":
    main()
