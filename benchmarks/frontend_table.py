"""Comparison table: per-frame RPE of every front end on held-out frames.

    python benchmarks/frontend_table.py path/to/7scenes_seq_a --start 450 --frames 150 \
        --network "Net_POSE (self-sup.)=runs/posenet_self/inference.pt" \
        --network "CeMNet (self-sup.)=runs/cemnet_self/inference.pt" \
        --network "CeMNet (semi-sup. 10%)=runs/cemnet_semi/inference.pt" --out out/frontend_table

Checkpoints: inference checkpoints, e.g. exported from a run's ``checkpoint_last.pt`` with
`cemslam.train.flow.export_checkpoint`.

Rows:
* each ``--network``: the network alone at its training resolution (Net_POSE: its regressed twist; CeMNet:
  ``MF†`` of its flow with valid-depth weights), scored on the consecutive pairs of the frame range;
* each CeMNet checkpoint through the product front end too (``--frontend cemnet`` at 320x240: network flow ->
  motion-field IRLS + Gauss-Newton), without and with the photometric/depth refinement;
* the classical front end (DIS flow) the same two ways;
* Open3D's hybrid RGB-D odometry.
Writes ``table.md`` and ``results.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling benchmark script


def network_rpe(ckpt_path: Path, seq_dir: Path, start: int, frames: int) -> dict[str, Any]:
    """Per-frame RPE of a checkpoint's network on the pairs (i, i+1) of ``[start, start+frames)``."""
    import torch

    from cemslam.config import config_from_record
    from cemslam.train.flow import PairDataset, TrainConfig, build_model, evaluate_rpe

    state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    cfg = config_from_record(TrainConfig(), state["config"])
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    ds = PairDataset([seq_dir], cfg.width, cfg.height, [start, start + frames], "frame", [1], cfg.dataset)
    cfg = config_from_record(cfg, {"val_max_pairs": 0})
    res = evaluate_rpe(model, cfg, ds, torch.device("cpu"))
    res["resolution"] = f"{cfg.width}x{cfg.height}"
    res["network"] = cfg.network
    res["step"] = int(state.get("step", -1))
    return res


def pipeline_rpe(seq_dir: Path, start: int, frames: int, overrides: list[str], out: Path) -> dict[str, Any]:
    from cemslam.config import load_config
    from cemslam.evaluation.metrics import rpe
    from cemslam.geometry.trajectory import read_tum
    from cemslam.slam.pipeline import run_sequence

    cfg = load_config(None, [f"dataset.start={start}", f"dataset.max_frames={frames}", "output.plot=false", *overrides])
    result = run_sequence(seq_dir, out, cfg)
    r = rpe(result.raw, read_tum(seq_dir / "groundtruth.txt"), 1, "f")
    return {"trans_rmse_m": r.trans.rmse, "rot_rmse_deg": r.rot_deg.rmse, "trans_mean_m": r.trans.mean,
            "rot_mean_deg": r.rot_deg.mean, "n_pairs": r.n_pairs, "resolution": "320x240 (working)",
            "fps": result.report["timing"]["fps"]}


def main() -> None:
    from cemslam.cli import add_renamed_option

    ap = argparse.ArgumentParser(description="per-frame RPE of every front end on held-out frames")
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--start", type=int, default=450)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--network", action="append", default=[], metavar="NAME=CHECKPOINT")
    add_renamed_option(ap, "--model", "--network", append=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--no-open3d", action="store_true")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = {}
    from cemslam.train.flow import export_checkpoint

    for n_network, item in enumerate(args.network):
        name, src = item.split("=", 1)
        path = str(export_checkpoint(src, args.out / f"network_{n_network}.pt"))
        net_row = network_rpe(Path(path), args.sequence, args.start, args.frames)
        rows[f"{name}: network alone"] = net_row
        if net_row["network"] == "cemnet":
            for refine in (0, 8):
                label = f"{name}: front end, MF† IRLS" + (" + refinement" if refine else "")
                rows[label] = pipeline_rpe(
                    args.sequence, args.start, args.frames,
                    ["frontend.method=cemnet", f"frontend.checkpoint={path}",
                     f"frontend.photometric_iterations={refine}"],
                    args.out / f"run_{len(rows)}")
    for refine in (0, 8):
        label = "classical (DIS): front end, MF† IRLS" + (" + refinement" if refine else "")
        rows[label] = pipeline_rpe(args.sequence, args.start, args.frames,
                                   [f"frontend.photometric_iterations={refine}"], args.out / f"run_{len(rows)}")
    if not args.no_open3d:
        from open3d_baseline import open3d_raw

        from cemslam.evaluation.metrics import rpe
        from cemslam.geometry.trajectory import read_tum

        traj, fps = open3d_raw(args.sequence, args.start, args.frames)
        r = rpe(traj, read_tum(args.sequence / "groundtruth.txt"), 1, "f")  # type: ignore[arg-type]
        rows["Open3D hybrid RGB-D odometry"] = {"trans_rmse_m": r.trans.rmse, "rot_rmse_deg": r.rot_deg.rmse,
                                                "trans_mean_m": r.trans.mean, "rot_mean_deg": r.rot_deg.mean,
                                                "n_pairs": r.n_pairs, "resolution": "640x480", "fps": fps}
    lines = [f"Per-frame RPE on {args.sequence.name} frames {args.start}-{args.start + args.frames - 1}", "",
             "| front end | resolution | RPE trans RMSE (m) | RPE rot RMSE (deg) | pairs |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['resolution']} | {r['trans_rmse_m']:.5f} | {r['rot_rmse_deg']:.4f} | {r['n_pairs']} |")
    from tables import write_table

    write_table(args.out, lines, rows)


if __name__ == "__main__":
    main()
