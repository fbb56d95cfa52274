"""How much of a per-frame RPE the ground truth itself may hold: its jitter against the trajectories' smoothness.

    python benchmarks/gt_jitter.py path/to/bonn_crowd_dev_b out/cemnet2/trajectory_raw.tum \
        out/classical/trajectory_raw.tum --out out/gt_jitter.json

A camera carried by hand or on a robot turns smoothly at 30 Hz: from one frame to the next its angular velocity
changes little. The second difference of the per-frame relative rotations (``log(R_i^T R_i+1)`` minus the pair
before's, degrees) is therefore small for the true motion, and what a trajectory adds to it is noise. If the
ground truth's poses carry white noise of ``s`` (rms rotation angle per pose), its second difference has an rms of
``sqrt(6) s`` on top of the true motion's, and its per-frame RPE against a perfect estimate is ``sqrt(2) s``. With
``g`` the ground truth's rms second difference and ``e`` the smallest of the trajectories' (the true motion's is at
most that), the ground truth alone accounts for a per-frame rotation RPE between ``sqrt((g^2 - e^2) / 3)`` and
``g / sqrt(3)``: no estimate can be expected to score below that range. The same for translation (mm).
The bound assumes the noise is independent from pose to pose; interpolated ground truth at frame times correlates
neighbouring poses and makes the true floor somewhat lower.

Prints, for the ground truth at the frame times of the first trajectory and for each trajectory: the rms of the
per-frame rotation (deg) and translation (mm), the rms of their second differences, and the floor range; writes
the same to ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def second_differences(T_world_cam: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                            np.ndarray]:
    """Per-frame relative rotation vectors (M, 3) degrees and translations (M, 3) mm of poses (N, 4, 4), over the
    consecutive pairs whose poses are both ``ok`` ((N,) bool), and their second differences over the consecutive
    triples (K, 3)."""
    from cemslam.geometry.lie import so3_log

    if T_world_cam.ndim != 3 or T_world_cam.shape[1:] != (4, 4) or T_world_cam.shape[0] < 3:
        raise ValueError(f"need (N >= 3, 4, 4) poses, got {T_world_cam.shape}")
    T = np.where(ok[:, None, None], T_world_cam, np.eye(4))
    rel = np.linalg.inv(T[:-1]) @ T[1:]
    rot = np.degrees(np.array([so3_log(R) for R in rel[:, :3, :3]]))
    trans = rel[:, :3, 3] * 1000.0
    pair = ok[:-1] & ok[1:]
    triple = pair[:-1] & pair[1:]
    return rot[pair], trans[pair], np.diff(rot, axis=0)[triple], np.diff(trans, axis=0)[triple]


def rms(x: np.ndarray) -> float:
    """Root mean square of the rows' norms of ``x`` (M, 3)."""
    return float(np.sqrt(np.mean(np.sum(x * x, axis=1))))


def floor_range(g: float, e: float) -> tuple[float, float]:
    """The per-frame RPE the ground truth alone accounts for, from its rms second difference ``g`` and the smallest
    trajectory's ``e`` (see the module docstring)."""
    return float(np.sqrt(max(g * g - e * e, 0.0) / 3.0)), float(g / np.sqrt(3.0))


def main() -> None:
    from cemslam.geometry.trajectory import read_tum

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", type=Path, help="TUM folder with groundtruth.txt")
    ap.add_argument("trajectories", type=Path, nargs="+", help="TUM trajectory files of runs on it")
    ap.add_argument("--out", type=Path, default=None, help="JSON file to write")
    args = ap.parse_args()
    gt = read_tum(args.sequence / "groundtruth.txt")
    estimates = {str(path): read_tum(path) for path in args.trajectories}
    times = estimates[str(args.trajectories[0])].timestamps_s
    for name, est in estimates.items():
        if len(est.timestamps_s) != len(times) or not np.allclose(est.timestamps_s, times):
            raise SystemExit(f"{name}: the trajectories must share their timestamps")
    gt_at = np.asarray(gt.interpolate(times))
    # Frames without a ground-truth pose break the pairs and triples they belong to, in every trajectory alike.
    keep = np.isfinite(gt_at.reshape(len(times), -1)).all(axis=1)
    named = {"ground truth": gt_at, **{name: est.T_world_cam for name, est in estimates.items()}}
    rows: dict[str, Any] = {}
    for name, T in named.items():
        rot, trans, d2r, d2t = second_differences(T, keep)
        rows[name] = {"rot_rms_deg": rms(rot), "trans_rms_mm": rms(trans), "rot_second_diff_rms_deg": rms(d2r),
                      "trans_second_diff_rms_mm": rms(d2t)}
    est_rows = [v for k, v in rows.items() if k != "ground truth"]
    g = rows["ground truth"]
    rot_floor = floor_range(g["rot_second_diff_rms_deg"], min(r["rot_second_diff_rms_deg"] for r in est_rows))
    trans_floor = floor_range(g["trans_second_diff_rms_mm"], min(r["trans_second_diff_rms_mm"] for r in est_rows))
    print(f"{args.sequence.name}: {int(keep.sum())} frames with ground truth ({int((~keep).sum())} without)")
    print("| trajectory | rotation rms deg/frame | its 2nd difference | translation rms mm/frame | its 2nd difference |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['rot_rms_deg']:.3f} | {r['rot_second_diff_rms_deg']:.3f} | {r['trans_rms_mm']:.2f} | "
              f"{r['trans_second_diff_rms_mm']:.2f} |")
    print(f"per-frame RPE the ground truth alone accounts for: rotation {rot_floor[0]:.3f}-{rot_floor[1]:.3f} deg, "
          f"translation {trans_floor[0]:.2f}-{trans_floor[1]:.2f} mm")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"sequence": str(args.sequence), "rows": rows,
                                        "rot_floor_deg": rot_floor, "trans_floor_mm": trans_floor}, indent=2) + "\n")


if __name__ == "__main__":
    main()
