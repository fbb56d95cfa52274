"""Raw front end versus Open3D's hybrid RGB-D odometry on the same frames, same intrinsics.

    python benchmarks/open3d_baseline.py path/to/7scenes_seq_a --start 0 --frames 200 --out out/bench_o3d

Prints a table and writes ``results.json`` plus both raw trajectories (TUM) to ``--out``. Open3D runs
``compute_rgbd_odometry(cur, prev, K, I, RGBDOdometryJacobianFromHybridTerm(), OdometryOption())`` frame to
frame (its default depth range, 4 m truncation) and its motions are chained exactly as cemslam's raw
trajectory is. Both are scored with `cemslam.evaluation.metrics.evaluate` (RPE per frame, per second, ATE se3).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def open3d_raw(seq_dir: Path, start: int, frames: int) -> tuple[object, float]:
    """Chained Open3D hybrid odometry. Returns ``(Trajectory, frames per second)``."""
    import cv2
    import open3d as o3d

    from cemslam.geometry.trajectory import Trajectory
    from cemslam.io.tum import DatasetConfig, TumSequence

    cv2.setNumThreads(1)
    seq = TumSequence(seq_dir, DatasetConfig(start=start, max_frames=frames))
    K = seq.intrinsics
    intr = o3d.camera.PinholeCameraIntrinsic(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
    option = o3d.pipelines.odometry.OdometryOption()
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
    poses = [np.eye(4)]
    prev = None
    failures = 0
    t0 = time.perf_counter()
    for f in seq:
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(f.rgb), o3d.geometry.Image(f.depth_m), depth_scale=1.0, depth_trunc=4.0,
            convert_rgb_to_intensity=True,
        )
        if prev is not None:
            # Returns T_target_source = T_prev_cur (source = current frame, target = previous).
            ok, T_prev_cur, _ = o3d.pipelines.odometry.compute_rgbd_odometry(rgbd, prev, intr, np.eye(4), jac, option)
            failures += not ok
            poses.append(poses[-1] @ T_prev_cur)
        prev = rgbd
    fps = len(seq) / (time.perf_counter() - t0)
    return Trajectory(seq.timestamps_s.copy(), np.stack(poses)), fps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    from cemslam.config import load_config
    from cemslam.evaluation.metrics import evaluate, format_metrics_table
    from cemslam.geometry.trajectory import read_tum, write_tum
    from cemslam.slam.pipeline import run_sequence

    args.out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(None, [f"dataset.start={args.start}", f"dataset.max_frames={args.frames}"])
    ours = run_sequence(args.sequence, args.out / "cemslam", cfg)
    o3d_traj, o3d_fps = open3d_raw(args.sequence, args.start, args.frames)
    write_tum(args.out / "open3d_raw.tum", o3d_traj)  # type: ignore[arg-type]
    gt = read_tum(args.sequence / "groundtruth.txt")
    results = {
        "cemslam raw": evaluate(ours.raw, gt),
        "cemslam optimized": evaluate(ours.optimized, gt),
        "open3d hybrid": evaluate(o3d_traj, gt),  # type: ignore[arg-type]
    }
    speed = {"cemslam_fps": ours.report["timing"]["fps"], "open3d_fps": o3d_fps}
    print(f"{args.sequence} frames {args.start}-{args.start + args.frames - 1}")
    print(format_metrics_table(results))
    print(f"speed: cemslam {speed['cemslam_fps']:.2f} frames/s (whole run), open3d {o3d_fps:.2f} frames/s (odometry only)")
    (args.out / "results.json").write_text(json.dumps({"metrics": results, "speed": speed}, indent=2) + "\n")


if __name__ == "__main__":
    main()
