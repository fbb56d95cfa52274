"""``cemslam bench``: accuracy, speed and memory of every front end, raw and optimized, in one table.

Each (sequence, front end) runs `cemslam.slam.pipeline.run_sequence` in a fresh child process, one after the
other, so its timing and peak memory are its own: the child reports the run's ``report.json`` figures
plus its peak resident set size (``getrusage(RUSAGE_SELF).ru_maxrss``) and the RSS right after the
imports (MiB, ``VmHWM``). The parent scores both trajectories with `cemslam.evaluation.metrics.evaluate`
(RPE per frame and per second, translation and rotation; ATE), and writes ``bench.json``, ``bench.md``
(table, ratios against the
Open3D peers from the same run, the machine) and plots.

The scaling run (``--scaling``) tracks the first 100, 1,000, 10,000 ... frames of one long sequence with
one front end and checks that peak memory stays flat and time grows linearly.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cemslam.errors import CemslamError
from cemslam.frontend.registry import FRONTEND_METHODS
from cemslam.machine import core_speed, machine_info

log = logging.getLogger(__name__)

ACCURACY_PEER = "open3d_legacy"
SPEED_PEER = "open3d_tensor"


class BenchError(CemslamError):
    """A bench child run failed."""


# --------------------------------------------------------------------------------------------------
# Child process
# --------------------------------------------------------------------------------------------------


def _rss_mb() -> float:
    """Current resident set size of this process, MiB (Linux ``/proc/self/statm``; NaN elsewhere)."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def _peak_rss_mb() -> float:
    """Peak resident set size of this process, MiB: ``VmHWM`` of ``/proc/self/status`` (Linux).

    Not ``getrusage(RUSAGE_SELF).ru_maxrss``: Linux carries that over from the parent's RSS at fork time,
    so a child of a big parent would report the parent's size.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child_main(argv: list[str]) -> int:
    """Entry of a child: ``SEQ OUT_DIR RESULT_JSON [KEY=VALUE ...]``; runs the pipeline, writes the result."""
    seq, out, result_path, *overrides = argv
    t_start = time.perf_counter()
    from cemslam.config import load_config
    from cemslam.slam.pipeline import run_sequence

    rss_imports = _rss_mb()
    config = load_config(None, overrides + ["output.keyframe_marginals=false"])
    t0 = time.perf_counter()
    res = run_sequence(seq, out, config)
    t_run = time.perf_counter() - t0
    rss_end = _rss_mb()  # what the run still holds (the peak may be a transient)
    r = res.report
    out_json = {
        "n_frames": r["n_frames"],
        "keyframes": r["keyframes"],
        "loop_closures": len(r["loop_closures"]),
        "frontend": r["frontend"],
        "timing": r["timing"],
        "backend": r["backend"],
        "process_s": time.perf_counter() - t_start,
        "run_s": t_run,
        "rss_after_imports_mb": rss_imports,
        "rss_end_mb": rss_end,
        "peak_rss_mb": _peak_rss_mb(),
    }
    Path(result_path).write_text(json.dumps(out_json, indent=2, default=float) + "\n")
    return 0


def _run_child(seq: Path, out: Path, overrides: list[str], timeout_s: float | None = None) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    result = out / "child.json"
    result.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "cemslam.bench", "--child", str(seq), str(out), str(result), *overrides]
    log.info("bench child: %s", " ".join(cmd))
    t0, cpu0 = time.perf_counter(), _children_cpu_s()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    wall_s, cpu1 = time.perf_counter() - t0, _children_cpu_s()
    (out / "child.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0 or not result.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise BenchError(f"{seq}: bench run {' '.join(overrides)} failed ({tail[0]}); log in {out / 'child.log'}")
    child = json.loads(result.read_text())
    child["process_wall_s"] = wall_s  # the whole child process: interpreter start, imports, the run, its outputs
    # The CPU it used, its own workers included: the same work takes more of it when the host gives the machine less
    child["process_cpu_s"] = cpu1 - cpu0
    return child


def _children_cpu_s() -> float:
    """User + system CPU seconds of this process's finished children and theirs."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


# --------------------------------------------------------------------------------------------------
# Scoring (the machine probe: cemslam.machine)
# --------------------------------------------------------------------------------------------------


def _speed_text(speed: dict[str, Any]) -> str:
    if not speed:
        return "n/a"
    return f"{speed['one_core_s']:.2f} s alone, {'/'.join(f'{t:.2f}' for t in speed['all_cores_s'])} s on all cores"


def _score(run_dir: Path, gt_path: Path | None, align: str, max_diff_s: float) -> dict[str, Any]:
    from cemslam.evaluation.metrics import evaluate
    from cemslam.geometry.trajectory import read_tum

    if gt_path is None:
        return {}
    gt = read_tum(gt_path)
    out = {}
    for name in ("raw", "optimized"):
        m = evaluate(read_tum(run_dir / f"trajectory_{name}.tum"), gt, align=align, max_diff_s=max_diff_s)  # type: ignore[arg-type]
        ps = m["rpe_per_second"]
        out[name] = {
            "rpe_frame_trans_m": m["rpe_per_frame"]["trans_m"]["rmse"],
            "rpe_frame_rot_deg": m["rpe_per_frame"]["rot_deg"]["rmse"],
            "rpe_second_trans_m": ps["trans_m"]["rmse"] if ps else None,
            "rpe_second_rot_deg": ps["rot_deg"]["rmse"] if ps else None,
            "ate_m": m["ate"]["rmse"],
            "n_matched": m["n_matched"],
        }
    return out


def _row(fe: str, child: dict[str, Any], metrics: dict[str, Any]) -> dict[str, Any]:
    t = child["timing"]
    return {
        "frontend": fe,
        "name": child["frontend"].get("name", fe),
        "n_frames": child["n_frames"],
        "keyframes": child["keyframes"],
        "loop_closures": child["loop_closures"],
        "failures": child["frontend"].get("failures"),
        "fps": t["fps"],
        "frame_ms": t.get("frame_ms"),
        "run_s": child["run_s"],
        "process_s": child["process_s"],
        "process_wall_s": child.get("process_wall_s"),
        "process_cpu_s": child.get("process_cpu_s"),
        "startup_s": (child["process_wall_s"] - child["run_s"]) if child.get("process_wall_s") else None,
        "peak_rss_mb": child["peak_rss_mb"],
        "rss_after_imports_mb": child["rss_after_imports_mb"],
        "metrics": metrics,
    }


def _ratios(rows: list[dict[str, Any]]) -> None:
    """Add ``ratios`` (RPE against the accuracy peer, fps against the speed peer) to each row, in place."""
    by = {r["frontend"]: r for r in rows}
    acc = by.get(ACCURACY_PEER)
    spd = by.get(SPEED_PEER)
    for r in rows:
        ratios: dict[str, float | None] = {}
        for kind in ("raw", "optimized"):
            try:
                ratios[f"rpe_frame_trans_vs_{ACCURACY_PEER}_{kind}"] = (
                    r["metrics"][kind]["rpe_frame_trans_m"] / acc["metrics"][kind]["rpe_frame_trans_m"])  # type: ignore[index]
            except (KeyError, TypeError, ZeroDivisionError):
                ratios[f"rpe_frame_trans_vs_{ACCURACY_PEER}_{kind}"] = None
        ratios[f"fps_vs_{SPEED_PEER}"] = r["fps"] / spd["fps"] if spd else None
        r["ratios"] = ratios


# --------------------------------------------------------------------------------------------------
# Plots and tables
# --------------------------------------------------------------------------------------------------


def _plot_sequence(path_traj: Path, path_err: Path, runs: dict[str, Path], gt_path: Path | None, align: str,
                   max_diff_s: float) -> None:
    from cemslam.evaluation.metrics import ate, rpe
    from cemslam.evaluation.plots import pyplot
    from cemslam.geometry.trajectory import read_tum

    plt = pyplot()
    gt = read_tum(gt_path) if gt_path is not None else None
    fig, ax = plt.subplots(figsize=(7, 6))
    if gt is not None:
        ax.plot(gt.positions_xyz[:, 0], gt.positions_xyz[:, 1], "k-", lw=2, label="ground truth")
    fig2, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for fe, d in runs.items():
        est = read_tum(d / "trajectory_optimized.tum")
        p = est.positions_xyz
        if gt is not None:
            a = ate(est, gt, align=align, max_diff_s=max_diff_s)  # type: ignore[arg-type]
            T = a.T_gt_est_alignment
            p = p @ T[:3, :3].T + T[:3, 3]
            t0 = float(gt.timestamps_s[0])
            axes[0].plot(est.timestamps_s[a.est_indices] - t0, a.errors_m, lw=1, label=fe)
            for kind in ("raw", "optimized"):
                tr = read_tum(d / f"trajectory_{kind}.tum")
                r = rpe(tr, gt, 1, "f", max_diff_s)
                ts = tr.timestamps_s[r.pairs[:, 1]] - t0 if r.pairs.size else np.zeros(0)
                if kind == "optimized":
                    axes[1].plot(ts, r.trans_errors_m, lw=0.7, label=fe)
        ax.plot(p[:, 0], p[:, 1], lw=1, label=f"{fe} (optimized)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title("top view, estimates aligned to ground truth")
    fig.tight_layout()
    fig.savefig(path_traj, dpi=110)
    plt.close(fig)
    axes[0].set_ylabel("ATE position error (m)")
    axes[1].set_ylabel("RPE per frame (m)")
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8)
    axes[0].set_title("optimized trajectories: error over time")
    fig2.tight_layout()
    fig2.savefig(path_err, dpi=110)
    plt.close(fig2)


def _f(v: Any, digits: int) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def markdown_table(result: dict[str, Any]) -> str:
    """``bench.md``: one table per sequence, the ratios, the machine."""
    lines = ["# cemslam bench", ""]
    m = result["machine"]
    lines += [f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_gb']:.1f} GB; load average at start "
              f"{', '.join(f'{x:.1f}' for x in result['load_start'])}, at end "
              f"{', '.join(f'{x:.1f}' for x in result['load_end'])}; "
              + ", ".join(f"{k} {v}" for k, v in m["versions"].items()) + ".", "",
              f"Core speed (a fixed Python loop; lower is faster, see `cemslam.machine.core_speed`): at start "
              f"{_speed_text(result.get('core_speed_start', {}))}, at end {_speed_text(result.get('core_speed_end', {}))}.",
              "",
              f"Command: `{result['command']}`", ""]
    for seq in result["sequences"]:
        lines += [f"## {seq['sequence']} ({seq['rows'][0]['n_frames'] if seq['rows'] else 0} frames)", ""]
        lines += ["| front end | traj | RPE m/frame | RPE deg/frame | RPE m/s | RPE deg/s | ATE m | fps | "
                  "ms/frame p50/p90/p99 | start-up s | process s | CPU s | peak RSS MB | loops |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in seq["rows"]:
            fm = r.get("frame_ms") or {}
            for kind in ("raw", "optimized"):
                mm = r["metrics"].get(kind, {})
                speed = (f"{r['fps']:.1f}", f"{_f(fm.get('p50'), 0)}/{_f(fm.get('p90'), 0)}/{_f(fm.get('p99'), 0)}",
                         _f(r.get("startup_s"), 1), _f(r.get("process_wall_s"), 1), _f(r.get("process_cpu_s"), 1),
                         f"{r['peak_rss_mb']:.0f}", str(r["loop_closures"])) if kind == "raw" else ("",) * 7
                lines.append(
                    f"| {r['frontend'] if kind == 'raw' else ''} | {kind} | {_f(mm.get('rpe_frame_trans_m'), 4)} | "
                    f"{_f(mm.get('rpe_frame_rot_deg'), 3)} | {_f(mm.get('rpe_second_trans_m'), 3)} | "
                    f"{_f(mm.get('rpe_second_rot_deg'), 2)} | {_f(mm.get('ate_m'), 4)} | " + " | ".join(speed) + " |")
        lines.append("")
        lines += [f"Ratios (same run): RPE m/frame against {ACCURACY_PEER} (raw / optimized), fps against "
                  f"{SPEED_PEER}:", ""]
        for r in seq["rows"]:
            q = r.get("ratios", {})
            lines.append(f"- {r['frontend']}: RPE x{_f(q.get(f'rpe_frame_trans_vs_{ACCURACY_PEER}_raw'), 2)} / "
                         f"x{_f(q.get(f'rpe_frame_trans_vs_{ACCURACY_PEER}_optimized'), 2)}, "
                         f"fps x{_f(q.get(f'fps_vs_{SPEED_PEER}'), 2)}")
        lines.append("")
    if result.get("scaling"):
        s = result["scaling"]
        lines += [f"## Scaling: {s['sequence']} ({s['frontend']})", "",
                  "| frames | run s | s per 1000 frames | fps | peak RSS MB | RSS at end MB | RSS after imports MB | "
                  "keyframes | loops |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in s["rows"]:
            lines.append(f"| {r['n_frames']} | {r['run_s']:.1f} | {1000 * r['run_s'] / r['n_frames']:.1f} | "
                         f"{r['fps']:.1f} | {r['peak_rss_mb']:.0f} | {_f(r.get('rss_end_mb'), 0)} | "
                         f"{r['rss_after_imports_mb']:.0f} | {r['keyframes']} | {r.get('loop_closures', 'n/a')} |")
        lines += ["", f"Peak RSS change from {s['rows'][-2]['n_frames'] if len(s['rows']) > 1 else '-'} to "
                  f"{s['rows'][-1]['n_frames']} frames: {_f(s.get('peak_rss_change'), 3)} "
                  f"(bar: <= 0.10); time per frame, last / second to last: {_f(s.get('time_per_frame_ratio'), 2)}", ""]
    lines += ["Notes: fps and ms/frame are the pipeline's wall clock from the first read to the final "
              "optimisation (`report.json` `timing`); process s is the whole child process (interpreter start, "
              "imports, the run, evaluation and outputs) and start-up s that minus the run itself; CPU s is the CPU time "
              "the child process and its workers used (user + system): for the same front end and sequence it rises "
              "when the machine is slower (a virtual machine's host taking time from it), so it tells the machine's "
              "state during each run, where the core-speed probe tells it at the start and the end. Each front end "
              "ran alone in a fresh process, one after another. Open3D peers run inside the same keyframe logic, "
              "pose graph and loop closure.", ""]
    return "\n".join(lines)


def _plot_scaling(path: Path, rows: list[dict[str, Any]]) -> None:
    from cemslam.evaluation.plots import pyplot

    plt = pyplot()
    n = np.array([r["n_frames"] for r in rows], dtype=float)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    a1.plot(n, [r["run_s"] for r in rows], "o-", label="measured")
    a1.plot(n, n * rows[-1]["run_s"] / n[-1], "k--", lw=0.8, label="linear through the last point")
    a1.set_xscale("log")
    a1.set_yscale("log")
    a1.set_xlabel("frames")
    a1.set_ylabel("run time (s)")
    a1.legend(fontsize=8)
    a2.plot(n, [r["peak_rss_mb"] for r in rows], "o-", label="peak RSS")
    a2.plot(n, [r.get("rss_end_mb", np.nan) for r in rows], "^-", label="RSS at the end of the run")
    a2.plot(n, [r["rss_after_imports_mb"] for r in rows], "s--", label="RSS after imports")
    a2.set_xscale("log")
    a2.set_xlabel("frames")
    a2.set_ylabel("MB")
    a2.set_ylim(bottom=0)
    a2.legend(fontsize=8)
    fig.suptitle("scaling: time and memory against sequence length")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------------


def run_bench(
    sequences: list[Path], out_dir: Path, frontends: list[str], max_frames: int | None = None,
    overrides: list[str] | None = None, scaling: Path | None = None, scaling_frames: list[int] | None = None,
    scaling_frontend: str = "classical", command: str = "", progress: bool = False,
) -> dict[str, Any]:
    """Run the bench and write ``bench.json``, ``bench.md`` and the plots to ``out_dir``.

    Args:
        sequences: TUM RGB-D folders.
        frontends: ``frontend.method`` values (`cemslam.frontend.registry.FRONTEND_METHODS`).
        max_frames: use only the first N frames of each sequence.
        overrides: ``key=value`` config overrides for every run.
        scaling: a long sequence for the scaling run (or None).
        scaling_frames: frame counts of the scaling run (default 100, 1000, 10000).

    Raises:
        CemslamError: unknown front end, missing sequence, or a failed run (`BenchError`).
    """
    from cemslam.config import load_config

    bad = [f for f in [*frontends, *([scaling_frontend] if scaling else [])] if f not in FRONTEND_METHODS]
    if bad:
        raise CemslamError(f"unknown front end(s) {', '.join(bad)}; choose from {', '.join(FRONTEND_METHODS)}")
    overrides = list(overrides or [])
    config = load_config(None, overrides)  # validate the overrides once, before any run
    for s in [*sequences, *([scaling] if scaling else [])]:
        if not Path(s).is_dir():
            raise CemslamError(f"{s}: sequence folder not found")
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"command": command, "machine": machine_info(), "load_start": list(os.getloadavg()),
                              "core_speed_start": core_speed(), "frontends": frontends, "max_frames": max_frames,
                              "overrides": overrides, "sequences": []}
    runs_total = len(sequences) * len(frontends)
    k = 0
    for seq in sequences:
        seq = Path(seq)
        gt_path = seq / "groundtruth.txt"
        rows, dirs = [], {}
        for fe in frontends:
            k += 1
            run_dir = out_dir / "runs" / f"{seq.name}_{fe}"
            ov = [f"frontend.method={fe}", *overrides]
            if max_frames:
                ov.append(f"dataset.max_frames={max_frames}")
            if progress:
                print(f"[{k}/{runs_total}] {seq.name}: {fe} ...", file=sys.stderr, flush=True)
            child = _run_child(seq, run_dir, ov)
            metrics = _score(run_dir, gt_path if gt_path.is_file() else None, config.eval.align,
                             config.eval.max_diff_s)
            rows.append(_row(fe, child, metrics))
            dirs[fe] = run_dir
        _ratios(rows)
        entry: dict[str, Any] = {"sequence": str(seq), "rows": rows, "plots": {}}
        if config.output.plot:
            tp, ep = out_dir / f"{seq.name}_trajectories.png", out_dir / f"{seq.name}_errors.png"
            _plot_sequence(tp, ep, dirs, gt_path if gt_path.is_file() else None, config.eval.align,
                           config.eval.max_diff_s)
            entry["plots"] = {"trajectories": tp.name, "errors": ep.name}
        result["sequences"].append(entry)
    if scaling is not None:
        result["scaling"] = run_scaling(scaling, out_dir, scaling_frames or [100, 1000, 10000], scaling_frontend,
                                        overrides, config.output.plot, progress)
    result["load_end"] = list(os.getloadavg())
    result["core_speed_end"] = core_speed()
    (out_dir / "bench.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out_dir / "bench.md").write_text(markdown_table(result))
    return result


def run_scaling(seq: Path, out_dir: Path, frames: list[int], frontend: str, overrides: list[str], plot: bool = True,
                progress: bool = False) -> dict[str, Any]:
    """Track the first N frames of ``seq`` for each N in ``frames`` (each in a fresh process)."""
    rows = []
    for n in sorted(frames):
        if progress:
            print(f"scaling: {n} frames ...", file=sys.stderr, flush=True)
        run_dir = out_dir / "scaling" / f"{n}"
        child = _run_child(Path(seq), run_dir, [f"frontend.method={frontend}", *overrides,
                                                f"dataset.max_frames={n}", "output.plot=false"])
        rows.append({"n_frames": child["n_frames"], "run_s": child["run_s"], "fps": child["timing"]["fps"],
                     "peak_rss_mb": child["peak_rss_mb"], "rss_after_imports_mb": child["rss_after_imports_mb"],
                     "rss_end_mb": child.get("rss_end_mb", float("nan")), "keyframes": child["keyframes"],
                     "loop_closures": child["loop_closures"],
                     "frame_ms": child["timing"].get("frame_ms")})
    out: dict[str, Any] = {"sequence": str(seq), "frontend": frontend, "rows": rows}
    if len(rows) >= 2:
        a, b = rows[-2], rows[-1]
        out["peak_rss_change"] = (b["peak_rss_mb"] - a["peak_rss_mb"]) / a["peak_rss_mb"]
        out["time_per_frame_ratio"] = (b["run_s"] / b["n_frames"]) / (a["run_s"] / a["n_frames"])
    if plot:
        _plot_scaling(out_dir / "scaling.png", rows)
        out["plot"] = "scaling.png"
    return out


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
        sys.exit(child_main(sys.argv[2:]))
    print("usage: cemslam bench ... (this module's main is the bench's child process)", file=sys.stderr)
    sys.exit(2)
