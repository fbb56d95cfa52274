"""Comparison table: the RGB-only mode (predicted depth) against RGB-D (sensor depth) on held-out frames.

    python benchmarks/rgb_only_table.py path/to/7scenes_seq_a --start 450 --frames 150 \
        --variant "depth term off=frontend.depth_term=false" \
        --variant "no refinement=frontend.photometric_iterations=0" --out out/rgb_only_table

Measures, on frames ``[start, start + frames)``:

* the depth network's error against the sensor depth at full resolution (pooled over all valid sensor
  pixels): AbsRel, RMSE (m), delta < 1.25; also after a per-frame median scaling (the shape alone);
* its speed on one thread: the network alone at its resolution, and the whole predictor (resize in and out);
* per-frame RPE (raw front-end chain) and ATE (raw and optimized) of the pipeline with sensor depth and with
  ``dataset.rgb_only`` (predicted depth everywhere), for the classical and the CeMNet front end, with the
  default configuration and with each ``--variant`` (config overrides, e.g. the depth term off).

Prints a Markdown table and the JSON; writes ``table.md`` and ``results.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np


def depth_error(seq_dir: Path, start: int, frames: int, checkpoint: str) -> dict[str, Any]:
    """Depth metrics and timing of the depth network on the frames of the range (sensor depth = truth)."""
    import cv2
    import torch

    from cemslam.frontend.depth_predictor import DepthPredictor
    from cemslam.io.tum import DatasetConfig, TumSequence
    from cemslam.train.depth_losses import depth_metrics

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    pred = DepthPredictor(checkpoint or None)
    seq = TumSequence(seq_dir, DatasetConfig(start=start, max_frames=frames))
    preds, gts, t_net, t_all, cpu_all = [], [], [], [], []
    for f in seq:
        c0, t0 = time.thread_time(), time.perf_counter()
        small = pred.predict_small(f.rgb)
        t1 = time.perf_counter()
        d = cv2.resize(small, (f.rgb.shape[1], f.rgb.shape[0]), interpolation=cv2.INTER_LINEAR)
        t2, c2 = time.perf_counter(), time.thread_time()
        t_net.append(t1 - t0)
        t_all.append(t2 - t0)
        cpu_all.append(c2 - c0)
        preds.append(d)
        gts.append(f.depth_m)
    P, G = np.stack(preds), np.stack(gts)
    scaled = []
    for p, g in zip(P, G, strict=True):
        m = g > 0
        scaled.append(p * (np.median(g[m]) / np.median(p[m])) if m.any() else p)
    return {
        "checkpoint": str(pred.path), "checkpoint_step": pred.step, "resolution": f"{pred.width}x{pred.height}",
        "n_frames": len(preds), "metric": depth_metrics(P, G), "median_scaled": depth_metrics(np.stack(scaled), G),
        "predict_ms_median": 1000 * statistics.median(t_all), "network_ms_median": 1000 * statistics.median(t_net),
        "predict_fps": 1 / statistics.median(t_all), "predict_cpu_ms_median": 1000 * statistics.median(cpu_all),
        "predict_cpu_fps": 1 / statistics.median(cpu_all),
        "timing_note": "wall clock (perf_counter) and CPU time of the calling thread (thread_time; torch and "
                       "OpenCV on 1 thread), medians over the frames; wall clock includes waiting for a core",
    }


def pipeline_run(seq_dir: Path, start: int, frames: int, overrides: list[str], out: Path) -> dict[str, Any]:
    """Per-frame RPE of the raw chain and ATE of the optimized trajectory of one pipeline run."""
    from cemslam.config import load_config
    from cemslam.evaluation.metrics import rpe
    from cemslam.geometry.trajectory import read_tum
    from cemslam.slam.pipeline import run_sequence

    cfg = load_config(None, [f"dataset.start={start}", f"dataset.max_frames={frames}", "output.plot=false", *overrides])
    result = run_sequence(seq_dir, out, cfg)
    gt = read_tum(seq_dir / "groundtruth.txt")
    r = rpe(result.raw, gt, 1, "f")
    m = result.report["metrics"]
    return {"rpe_trans_rmse_m": r.trans.rmse, "rpe_rot_rmse_deg": r.rot_deg.rmse, "n_pairs": r.n_pairs,
            "ate_optimized_m": m["optimized"]["ate"]["rmse"], "ate_raw_m": m["raw"]["ate"]["rmse"],
            "failures": result.report["frontend"]["failures"], "fps": result.report["timing"]["fps"],
            "depth": result.report["depth"]}


def main() -> None:
    ap = argparse.ArgumentParser(description="RGB-only (predicted depth) vs RGB-D on held-out frames")
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--start", type=int, default=450)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--depth-checkpoint", default="", help="depth network (default: the bundled one)")
    ap.add_argument("--frontend", action="append", choices=["classical", "cemnet"], default=None,
                    help="front ends to run (default: both)")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL=KEY=VALUE[;KEY=VALUE]",
                    help="extra RGB-D and RGB-only rows per front end with these config overrides (repeatable)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    frontends = args.frontend or ["classical", "cemnet"]

    depth = depth_error(args.sequence, args.start, args.frames, args.depth_checkpoint)
    runs: dict[str, dict[str, Any]] = {}
    variants = [("", [])] + [(v.split("=", 1)[0], v.split("=", 1)[1].split(";")) for v in args.variant]
    for fe in frontends:
        for k, (label, sets) in enumerate(variants):
            for mode in ("RGB-D", "RGB-only"):
                extra = [f"frontend.method={fe}", *sets]
                if mode == "RGB-only":
                    extra += ["dataset.rgb_only=true", f"mono_depth.checkpoint='{args.depth_checkpoint}'"]
                name = f"{fe} {mode}" + (f", {label}" if label else "")
                runs[name] = pipeline_run(args.sequence, args.start, args.frames, extra,
                                          args.out / f"{fe}_{mode.lower()}_{k}")

    dm, ds = depth["metric"], depth["median_scaled"]
    lines = [
        f"Frames {args.start}-{args.start + args.frames - 1} of {args.sequence.name}; depth network "
        f"{depth['checkpoint']} (step {depth['checkpoint_step']}, {depth['resolution']}).",
        "",
        "| depth | AbsRel | RMSE (m) | delta<1.25 |",
        "|---|---|---|---|",
        f"| predicted (metric) | {dm['abs_rel']:.4f} | {dm['rmse_m']:.4f} | {dm['delta1']:.3f} |",
        f"| predicted, per-frame median scaled | {ds['abs_rel']:.4f} | {ds['rmse_m']:.4f} | {ds['delta1']:.3f} |",
        "",
        f"Depth prediction on 1 thread: network {depth['network_ms_median']:.1f} ms, with resizing to the input size "
        f"{depth['predict_ms_median']:.1f} ms per frame ({depth['predict_fps']:.0f} fps; median wall clock); "
        f"CPU time {depth['predict_cpu_ms_median']:.1f} ms per frame ({depth['predict_cpu_fps']:.0f} fps).",
        "",
        "| front end | depth | RPE/frame trans (m) | RPE/frame rot (deg) | ATE raw (m) | ATE optimized (m) "
        "| failures | run fps |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in runs.items():
        fe, mode = name.split(" ", 1)
        base, _, label = mode.partition(", ")
        src = "sensor" if base == "RGB-D" else "predicted"
        depth_col = f"{base} ({src})" + (f", {label}" if label else "")
        lines.append(f"| {fe} | {depth_col} | {r['rpe_trans_rmse_m']:.4f} | {r['rpe_rot_rmse_deg']:.3f} | "
                     f"{r['ate_raw_m']:.4f} | {r['ate_optimized_m']:.4f} | {r['failures']} | {r['fps']:.1f} |")
    table = "\n".join(lines) + "\n"
    results = {"sequence": str(args.sequence), "start": args.start, "frames": args.frames, "depth": depth,
               "runs": runs}
    (args.out / "table.md").write_text(table)
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(table)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
