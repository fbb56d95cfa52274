"""Comparison table: camera motion on dynamic sequences (independently moving objects).

    python benchmarks/dynamic_table.py data/synth_dyn/test_300 data/synth_dyn/test_301 \
        data/synth_dyn/test_304 data/synth_dyn/test_305 \
        --network "Net_POSE=runs/posenet_self/checkpoint_last.pt" \
        --network "CeMNet^1 (shipped)=bundled" \
        --network "CeMNet^1 (fine-tuned on dynamic)=runs/dyn_cemnet1/checkpoint_last.pt" \
        --network "CeMNet^2 (self-sup.)=runs/dyn_cemnet2_self/checkpoint_last.pt" \
        --network "CeMNet^2 (semi-sup. 10%)=runs/dyn_cemnet2_semi/checkpoint_last.pt" --out out/dynamic_table

The sequences must be TUM folders written by ``cemslam synth --moving-objects K`` (``mask.txt`` + ``mask/``:
the per-pixel ground truth of the moving objects) with seeds not used for training.

Rows, all on every consecutive pair ``(i, i+1)`` of every sequence (errors pooled over the sequences):

* ``network alone``: each ``--network`` at its training resolution (Net_POSE: the regressed twist; CeMNet^1:
  ``MF†`` of its flow with valid-depth weights; CeMNet^2: the static layer's twist, ``MF†`` with the static
  mask times the depth validity); mask IoU for CeMNet^2 (dynamic layer of frame ``i`` against the ground-truth
  mask, resized to the network resolution, nearest);
* ``front end``: each CeMNet checkpoint (and the classical DIS flow) through the product front end at
  320x240 (`RgbdOdometry`: flow -> motion-field IRLS -> photometric/depth refinement), frame to frame with
  the previous motion as the initial guess (the raw chain of ``cemslam run``); CeMNet^2 leaves the pixels of
  its dynamic layer out. Mask IoU: CeMNet^2's dynamic layer; for the others the IRLS outliers, pixels whose
  flow misses the rigid reprojection under the final estimate by more than ``--outlier-px``;
* ``classical, Cauchy``: the classical front end with the stricter, redescending IRLS kernel; ``refinement on
  flow inliers``: the photometric/depth refinement restricted to the flow stage's IRLS inliers.

RPE per frame (no alignment needed): ``E = T_ref_cur_gt^-1 T_ref_cur_est``, translation ``||t(E)||`` (m) and
rotation ``angle(E)`` (deg). IoU is pooled (total intersection / total union over all frames). Writes
``table.md`` and ``results.json`` to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

_MAX_FRAMES = 0  # --frames: first N frames of each sequence (0: all)


def _n_frames(n: int) -> int:
    return min(n, _MAX_FRAMES) if _MAX_FRAMES > 0 else n


def _gt_masks(seq_dir: Path, n: int) -> list[np.ndarray]:
    """Ground-truth moving-object masks (H, W) bool of the first ``n`` frames (``mask.txt`` order)."""
    lines = [ln.split() for ln in (seq_dir / "mask.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    return [cv2.imread(str(seq_dir / name), cv2.IMREAD_UNCHANGED) > 0 for _, name in lines[:n]]


def _pose_errors(T_ref_cur_est: np.ndarray, T_ref_cur_gt: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of ``E = T_gt^-1 T_est``, both (4, 4)."""
    from cemslam.geometry.lie import se3_inv

    E = se3_inv(T_ref_cur_gt) @ T_ref_cur_est
    c = np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.arccos(c)))


class _Stats:
    """Pooled per-pair errors and mask IoU counts."""

    def __init__(self) -> None:
        self.et: list[float] = []
        self.er: list[float] = []
        self.inter = 0
        self.union = 0
        self.fps: list[float] = []

    def add_pose(self, et: float, er: float) -> None:
        self.et.append(et)
        self.er.append(er)

    def add_mask(self, pred: np.ndarray, gt: np.ndarray) -> None:
        self.inter += int(np.count_nonzero(pred & gt))
        self.union += int(np.count_nonzero(pred | gt))

    def row(self, resolution: str, iou: bool) -> dict[str, Any]:
        et, er = np.asarray(self.et), np.asarray(self.er)
        out: dict[str, Any] = {"trans_rmse_m": float(np.sqrt(np.mean(et**2))),
                               "rot_rmse_deg": float(np.sqrt(np.mean(er**2))),
                               "trans_mean_m": float(et.mean()), "rot_mean_deg": float(er.mean()),
                               "trans_median_m": float(np.median(et)), "n_pairs": int(et.size),
                               "resolution": resolution, "mask_iou": None}
        if iou:
            out["mask_iou"] = self.inter / max(self.union, 1)
        if self.fps:
            out["fps"] = float(np.median(self.fps))
        return out


def _load(ckpt: str, out_dir: Path, k: int) -> tuple[Path, dict[str, Any]]:
    """Export ``ckpt`` (``bundled``: the shipped CeMNet^1) to an inference checkpoint; return it and its config."""
    import torch

    from cemslam.frontend.flow_learned import BUNDLED_CHECKPOINT
    from cemslam.train.flow import export_checkpoint

    path = BUNDLED_CHECKPOINT if ckpt == "bundled" else export_checkpoint(ckpt, out_dir / f"network_{k}.pt")
    state = torch.load(path, map_location="cpu", weights_only=True)
    return Path(path), state


def network_rows(path: Path, state: dict[str, Any], seqs: list[Path]) -> dict[str, Any]:
    """The network alone at its training resolution on every consecutive pair of ``seqs``."""
    import torch

    from cemslam.config import config_from_record
    from cemslam.frontend.se3_torch import se3_exp
    from cemslam.geometry.lie import se3_inv
    from cemslam.train.flow import PairDataset, TrainConfig, _forward_twist, build_model

    cfg = config_from_record(TrainConfig(), state["config"])
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    model.eval()
    st = _Stats()
    for seq_dir in seqs:
        n_seq = len(PairDataset([seq_dir], cfg.width, cfg.height, [0.0, 1.0], "fraction", [1]).sequences[0])
        ds = PairDataset([seq_dir], cfg.width, cfg.height, [0, _n_frames(n_seq)], "frame", [1], cfg.dataset)
        gt_masks = _gt_masks(seq_dir, len(ds.sequences[0])) if cfg.network == "cemnet2" else []
        for k0 in range(0, len(ds), 8):
            items = [ds[t] for t in range(k0, min(k0 + 8, len(ds)))]
            batch = torch.utils.data.default_collate(items)
            with torch.no_grad():
                if cfg.network == "cemnet2":
                    out = model(batch["rgb0"], batch["rgb1"], batch["inv_depth0"], batch["inv_depth1"],
                                batch["depth_valid0"], batch["intrinsics"], noise=False)
                    twist, seg = out["twist_static"], out["seg"][:, 1].numpy() > 0.5
                else:
                    twist, _ = _forward_twist(model, cfg, batch)
                    seg = None
            T_cur_ref = se3_exp(twist.double()).numpy()
            for b, item in enumerate(items):
                T_gt = se3_inv(item["T_cur_ref"].double().numpy())
                st.add_pose(*_pose_errors(se3_inv(T_cur_ref[b]), T_gt))
                if seg is not None:
                    gt = cv2.resize(gt_masks[item["i"]].astype(np.uint8), (cfg.width, cfg.height),
                                    interpolation=cv2.INTER_NEAREST) > 0
                    st.add_mask(seg[b], gt)
    row = st.row(f"{cfg.width}x{cfg.height}", iou=cfg.network == "cemnet2")
    row.update(network=cfg.network, step=int(state.get("step", -1)))
    return row


def _outlier_mask(ref: Any, flow: np.ndarray, T_ref_cur: np.ndarray, outlier_px: float) -> np.ndarray:
    """Pixels of ``ref`` with depth whose flow misses the rigid reprojection under ``T_ref_cur`` by > outlier_px."""
    from cemslam.geometry.lie import se3_inv

    h, w = ref.depth_m.shape
    fx, fy, cx, cy = ref.intrinsics
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    Z = ref.depth_m.astype(np.float64)
    P = np.stack([(u - cx) * Z / fx, (v - cy) * Z / fy, Z], axis=-1)
    T = se3_inv(T_ref_cur)
    P1 = P @ T[:3, :3].T + T[:3, 3]
    z1 = np.where(P1[..., 2] > 1e-3, P1[..., 2], 1.0)
    du = u + flow[..., 0] - (fx * P1[..., 0] / z1 + cx)
    dv = v + flow[..., 1] - (fy * P1[..., 1] / z1 + cy)
    return (Z > 0) & (np.hypot(du, dv) > outlier_px)


_FRONTEND_SET: list[str] = []
"""``--set`` overrides of the front-end rows (`OdometryConfig` keys)."""


def frontend_row(seqs: list[Path], overrides: dict[str, Any], outlier_px: float) -> dict[str, Any]:
    """The product front end, frame to frame (initial guess: the previous motion), on every pair of ``seqs``."""
    from cemslam.config import load_dataclass
    from cemslam.frontend.odometry import OdometryConfig, RgbdOdometry
    from cemslam.geometry.lie import se3_inv
    from cemslam.geometry.trajectory import read_tum
    from cemslam.io.tum import TumSequence

    base = load_dataclass(OdometryConfig, None, _FRONTEND_SET)
    odo = RgbdOdometry(dataclasses.replace(base, **overrides))
    st = _Stats()
    for seq_dir in seqs:
        seq = TumSequence(seq_dir)
        gt = read_tum(seq_dir / "groundtruth.txt")
        gt_masks = _gt_masks(seq_dir, len(seq))
        prev, motion = None, np.eye(4)
        for i in range(_n_frames(len(seq))):
            f = seq.frame(i)
            cur = odo.prepare(f.rgb, f.depth_m, f.intrinsics.as_array(), i, f.timestamp_s)
            if prev is not None:
                t0 = time.perf_counter()
                out = odo.flow(prev, cur)
                flow, dyn = out if isinstance(out, tuple) else (out, None)
                res = odo.track_with_flow(prev, cur, flow, motion, dynamic_mask=dyn)
                st.fps.append(1.0 / (time.perf_counter() - t0))
                motion = res.T_ref_cur
                cur.dynamic_mask = res.dynamic_mask  # carried to the next pair, as in the pipeline
                cur.mover_pull = res.mover_pull
                if res.reference_dynamic_mask is not None:
                    dyn = res.reference_dynamic_mask  # what the estimate left out (after the evidence gate)
                T_gt = se3_inv(gt.T_world_cam[i - 1]) @ gt.T_world_cam[i]
                st.add_pose(*_pose_errors(res.T_ref_cur, T_gt))
                pred = dyn if dyn is not None else _outlier_mask(prev, flow, res.T_ref_cur, outlier_px)
                g = gt_masks[i - 1]
                if pred.shape != g.shape:
                    g = cv2.resize(g.astype(np.uint8), pred.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
                st.add_mask(pred, g)
            prev = cur
    h, w = prev.gray.shape if prev is not None else (0, 0)
    return st.row(f"{w}x{h} (working)", iou=True)


def main() -> None:
    import torch

    from cemslam.cli import add_renamed_option
    from cemslam.frontend.checkpoints import checkpoint_network
    ap = argparse.ArgumentParser(description="camera motion and mask IoU of every front end on dynamic sequences")
    ap.add_argument("sequences", type=Path, nargs="+")
    ap.add_argument("--network", action="append", default=[], metavar="NAME=CHECKPOINT",
                    help="a training checkpoint (or 'bundled' for the shipped CeMNet^1)")
    add_renamed_option(ap, "--model", "--network", append=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--outlier-px", type=float, default=3.0, help="IRLS outlier threshold of the mask IoU, pixels")
    ap.add_argument("--no-frontend", action="store_true", help="only the networks alone")
    ap.add_argument("--no-classical", action="store_true", help="leave out the classical front-end rows")
    ap.add_argument("--frames", type=int, default=0, help="use the first N frames of each sequence (0: all)")
    ap.add_argument("--merge", type=Path, action="append", default=[],
                    help="results.json of an earlier run (same sequences and --frames) whose rows come first")
    ap.add_argument("--set", dest="frontend_set", action="append", default=[], metavar="KEY=VALUE",
                    help="front-end setting of every front-end row (OdometryConfig, e.g. dynamic.gate=false)")
    args = ap.parse_args()
    _FRONTEND_SET.extend(args.frontend_set)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, Any]] = {}
    for path in args.merge:
        rows.update(json.loads(path.read_text()))
    global _MAX_FRAMES
    _MAX_FRAMES = args.frames
    for k, item in enumerate(args.network):
        name, src = item.split("=", 1)
        path, state = _load(src, args.out, k)
        rows[f"{name}: network alone"] = network_rows(path, state, args.sequences)
        print(f"{name}: network alone: {rows[f'{name}: network alone']}", flush=True)
        kind = checkpoint_network(state["config"])
        if kind in ("cemnet", "cemnet2") and not args.no_frontend:
            label = f"{name}: front end"
            rows[label] = frontend_row(args.sequences, {"method": kind, "checkpoint": str(path)}, args.outlier_px)
            print(f"{label}: {rows[label]}", flush=True)
    if not (args.no_frontend or args.no_classical):
        for label, ov in (("classical (DIS), Huber IRLS: front end", {}),
                          ("classical (DIS), Cauchy IRLS: front end", {"robust": "cauchy"}),
                          ("classical (DIS), Huber IRLS, refinement on flow inliers: front end",
                           {"refine_flow_inliers": True})):
            rows[label] = frontend_row(args.sequences, ov, args.outlier_px)
            print(f"{label}: {rows[label]}", flush=True)
    names = ", ".join(p.name for p in args.sequences)
    lines = [f"Per-frame RPE on the dynamic sequences {names} (all consecutive pairs, pooled)", "",
             "| method | resolution | RPE trans RMSE (m) | RPE trans mean (m) | RPE rot RMSE (deg) | mask IoU | pairs |",
             "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        iou = "-" if r["mask_iou"] is None else f"{r['mask_iou']:.3f}"
        lines.append(f"| {name} | {r['resolution']} | {r['trans_rmse_m']:.5f} | {r['trans_mean_m']:.5f} | "
                     f"{r['rot_rmse_deg']:.4f} | {iou} | {r['n_pairs']} |")
    from tables import write_table

    write_table(args.out, lines, rows)


if __name__ == "__main__":
    main()
