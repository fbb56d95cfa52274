"""Whole-process speed: ``cemslam run`` against a bare Open3D tensor odometry script on the same frames.

    python benchmarks/whole_process.py path/to/7scenes_seq_a --frames 200 --repeats 3 --out out/whole_process

The peer is what a user would write with Open3D alone: a fresh Python process that imports Open3D, reads each
colour and depth image (``o3d.t.io.read_image``), runs ``o3d.t.pipelines.odometry.rgbd_odometry_multi_scale``
(``Method.Hybrid``, the default criteria and parameters, depth scale and truncation as in the folder) frame to
frame, chains the motions and writes a TUM trajectory. Ours is ``cemslam run SEQ --out DIR --max-frames N -q``
with the defaults (reading, tracking, the pose graph, the evaluation, every output). Each is timed from process
start to exit (wall clock), alternating, ``--repeats`` times; the table has the medians. Writes ``results.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

PEER = r'''
import sys
import numpy as np
import open3d as o3d
seq, n, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
from cemslam.io.tum import TumSequence
s = TumSequence(seq)
fx, fy, cx, cy = s.intrinsics.fx, s.intrinsics.fy, s.intrinsics.cx, s.intrinsics.cy
K = o3d.core.Tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], o3d.core.Dtype.Float64)
odo = o3d.t.pipelines.odometry
T_world_cam = np.eye(4)
lines = []
prev = None
for i in range(min(n, len(s))):
    rgbd = o3d.t.geometry.RGBDImage(o3d.t.io.read_image(str(s.rgb_path(i))), o3d.t.io.read_image(str(s.depth_path(i))))
    if prev is not None:
        res = odo.rgbd_odometry_multi_scale(rgbd, prev, K, o3d.core.Tensor(np.eye(4)), 5000.0, 4.0,
                                            method=odo.Method.Hybrid)
        T_world_cam = T_world_cam @ np.linalg.inv(res.transformation.numpy())
    prev = rgbd
    lines.append(T_world_cam.copy())
np.save(out, np.stack(lines))
'''
"""The bare peer script (``SEQ N OUT.npy``). It uses cemslam only to list the folder's associated image paths."""


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:3])} ... failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path, help="TUM RGB-D folder")
    ap.add_argument("--frames", type=int, default=200, help="first N frames")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each, alternating")
    ap.add_argument("--out", type=Path, required=True, help="output folder: results.json, the runs")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="config override of the cemslam run")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    peer_script = args.out / "open3d_tensor_bare.py"
    peer_script.write_text(PEER)
    ours = [sys.executable, "-m", "cemslam", "run", str(args.sequence), "--out", str(args.out / "cemslam_run"),
            "--max-frames", str(args.frames), "-q", *[a for kv in args.overrides for a in ("--set", kv)]]
    peer = [sys.executable, str(peer_script), str(args.sequence), str(args.frames), str(args.out / "open3d_tensor.npy")]
    times: dict[str, list[float]] = {"cemslam run": [], "Open3D tensor, bare": []}
    for _ in range(args.repeats):
        times["cemslam run"].append(_timed(ours))
        times["Open3D tensor, bare"].append(_timed(peer))
    med = {k: statistics.median(v) for k, v in times.items()}
    rows = [f"| {k} | {med[k]:.2f} | {args.frames / med[k]:.1f} | {', '.join(f'{t:.2f}' for t in v)} |"
            for k, v in times.items()]
    ratio = med["Open3D tensor, bare"] / med["cemslam run"]
    table = "\n".join(["| process | wall s (median) | frames/s | runs (s) |", "|---|---|---|---|", *rows, "",
                       f"cemslam run is {ratio:.2f}x as fast as the bare Open3D tensor script ({args.frames} frames)."])
    print(table)
    (args.out / "results.json").write_text(json.dumps({"frames": args.frames, "times_s": times, "median_s": med,
                                                       "speed_ratio": ratio}, indent=2))


if __name__ == "__main__":
    main()
