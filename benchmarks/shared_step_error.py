"""How much of two estimators' per-frame error against a ground truth is one and the same error.

    python benchmarks/shared_step_error.py path/to/7scenes_seq_a/groundtruth.txt \
        out/bench/runs/7scenes_seq_a_classical/trajectory_optimized.tum \
        out/bench/runs/7scenes_seq_a_open3d_legacy/trajectory_optimized.tum --out out/shared_step_error.json

For every frame step ``i -> i+1`` present in all three trajectories (matched by timestamp within 1 ms), the step
error of an estimate is ``e_i = t(T_gt_step^-1 T_est_step)`` (translation, metres, in the ground truth's frame
``i+1``; the RPE per frame is its RMS). If ``e_a = n_a - g`` and ``e_b = n_b - g`` with estimator noises ``n_a``,
``n_b`` independent of each other and of a ground-truth error ``g``, then ``mean(e_a . e_b)`` estimates
``E|g|^2``: the part no estimator of the true motion can remove. Printed (millimetres): each RMSE, that shared
part, and what is left to each; then the frames where both are farthest from the ground truth, with how far
apart the two estimates are there. The independence assumption is an idealisation (both estimators see the same
images), so read the shared part as an upper bound of the ground truth's own error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cemslam.geometry.lie import se3_inv
from cemslam.geometry.trajectory import Trajectory, read_tum


def step_errors(gt: Trajectory, est: Trajectory, stamps: np.ndarray) -> np.ndarray:
    """(M - 1, 3) translation error, metres, of each step between consecutive ``stamps`` ((M,) seconds)."""
    def at(traj: Trajectory) -> np.ndarray:
        idx = np.searchsorted(traj.timestamps_s, stamps - 1e-3)
        return traj.T_world_cam[idx]

    G, E = at(gt), at(est)
    out = np.empty((len(stamps) - 1, 3))
    for k in range(len(stamps) - 1):
        dg = se3_inv(G[k]) @ G[k + 1]
        de = se3_inv(E[k]) @ E[k + 1]
        out[k] = (se3_inv(dg) @ de)[:3, 3]
    return out


def common_stamps(*trajs: Trajectory, tol_s: float = 1e-3) -> np.ndarray:
    """Timestamps of the first trajectory that every other one has within ``tol_s``."""
    stamps = trajs[0].timestamps_s
    keep = np.ones(stamps.size, bool)
    for t in trajs[1:]:
        j = np.clip(np.searchsorted(t.timestamps_s, stamps), 1, len(t) - 1)
        near = np.minimum(np.abs(t.timestamps_s[j] - stamps), np.abs(t.timestamps_s[j - 1] - stamps))
        keep &= near <= tol_s
    return stamps[keep]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("groundtruth", type=Path)
    ap.add_argument("estimate_a", type=Path)
    ap.add_argument("estimate_b", type=Path)
    ap.add_argument("--worst", type=int, default=10, help="frames listed")
    ap.add_argument("--out", type=Path, help="also write the numbers as JSON")
    args = ap.parse_args(argv)
    gt, a, b = read_tum(args.groundtruth), read_tum(args.estimate_a), read_tum(args.estimate_b)
    stamps = common_stamps(gt, a, b)
    if stamps.size < 3:
        print("fewer than 3 common timestamps", file=sys.stderr)
        return 1
    ea, eb = step_errors(gt, a, stamps), step_errors(gt, b, stamps)
    ms_a, ms_b = float((ea**2).sum(1).mean()), float((eb**2).sum(1).mean())
    shared = float((ea * eb).sum(1).mean())
    mm = 1e3
    res = {
        "steps": int(len(ea)),
        "rmse_a_mm": mm * np.sqrt(ms_a), "rmse_b_mm": mm * np.sqrt(ms_b),
        "shared_mm": mm * np.sqrt(max(shared, 0.0)),
        "own_a_mm": mm * np.sqrt(max(ms_a - shared, 0.0)), "own_b_mm": mm * np.sqrt(max(ms_b - shared, 0.0)),
    }
    print(f"{res['steps']} steps: RPE/frame {res['rmse_a_mm']:.2f} mm ({args.estimate_a.name} a), "
          f"{res['rmse_b_mm']:.2f} mm (b); shared {res['shared_mm']:.2f} mm; own: a {res['own_a_mm']:.2f}, "
          f"b {res['own_b_mm']:.2f} mm")
    both = np.minimum(np.linalg.norm(ea, axis=1), np.linalg.norm(eb, axis=1))
    worst = []
    for k in np.argsort(both)[::-1][: args.worst]:
        row = {"step": int(k), "t_s": float(stamps[k]), "a_mm": mm * float(np.linalg.norm(ea[k])),
               "b_mm": mm * float(np.linalg.norm(eb[k])), "a_minus_b_mm": mm * float(np.linalg.norm(ea[k] - eb[k]))}
        worst.append(row)
        print(f"  step {row['step']:4d}: a {row['a_mm']:5.1f} mm, b {row['b_mm']:5.1f} mm off the ground truth; "
              f"a and b {row['a_minus_b_mm']:4.1f} mm apart")
    res["worst"] = worst
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
