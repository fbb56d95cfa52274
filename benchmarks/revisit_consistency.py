"""Ground-truth-free score of trajectories: how well they put the depth of frames far apart in time on each other.

    python benchmarks/revisit_consistency.py path/to/7scenes_seq_a \
        path/to/7scenes_seq_a/groundtruth.txt out/a/trajectory_optimized.tum out/b/trajectory_optimized.tum \
        --report out/a/report.json --stride 10 --gap 60

Frames ``0, stride, 2 stride, ...`` of the sequence (minus those ``report.json`` lists under ``repeated_frames``,
whose depth may not show their timestamp's moment) are back-projected at full resolution with the sequence's
``calibration.txt`` (pixel centres at integer coordinates), every ``width // 160``-th pixel in x and y. For each
pair at least ``gap`` frames apart (revisits: where drift shows), frame ``a``'s points are moved into frame ``b``
with the trajectory's ``inv(T_world_b) @ T_world_a``, projected to the nearest pixel, and compared with frame
``b``'s point there along its normal (central differences of its point map); residuals over ``gate`` are outliers.
Printed per trajectory, on the pairs every trajectory scores (at least 1000 inliers): the RMS and the median of
the absolute point-to-plane residual (mm), the median of the per-pair RMS, the inlier count, and on what fraction
of those pairs it beats the first trajectory given.

Why: a ground truth that is itself an estimate (7-Scenes' comes from KinectFusion on the same depth) can prefer a
wrong trajectory. On a synthetic 320x240 sequence (120 frames, seed 2, 3 mm depth noise; exact ground truth;
``--stride 4 --gap 20``) this score ranks the ground truth first and the rest in the order of their ATE: ground
truth 11.267 mm RMS, consistent model (ATE 0.0043 m) 11.281, no model (0.0064 m) 11.331, model with Open3D's
integration/ray-cast mismatch (0.0143 m) 11.936. What it says on 7-Scenes: docs/tuning.md (keyframe model).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from cemslam.geometry.trajectory import Trajectory, read_tum


def _list(path: Path) -> list[tuple[float, str]]:
    rows = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts and not line.startswith("#"):
            rows.append((float(parts[0]), parts[1]))
    return rows


class DepthFrames:
    """Back-projected, subsampled full-resolution depth of every ``stride``-th frame of a TUM folder.

    Args:
        seq: the sequence folder (``depth.txt``, ``depth/``, ``calibration.txt``).
        stride: use frames ``0, stride, 2 stride, ...``.
        skip: sequence positions to leave out (repeated images).
        depth_scale: depth PNG value per metre.
        depth_max_m: farther depth is not used, metres.
    """

    def __init__(self, seq: Path, stride: int, skip: set[int], depth_scale: float = 5000.0,
                 depth_max_m: float = 3.0) -> None:
        self.fx, self.fy, self.cx, self.cy = (float(v) for v in (seq / "calibration.txt").read_text().split()[:4])
        rows = _list(seq / "depth.txt")
        self.frames = [k for k in range(0, len(rows), stride) if k not in skip]
        self.stamps = np.array([rows[k][0] for k in self.frames])
        self.points: list[np.ndarray] = []  # (M, 3) subsampled points of each frame, camera frame, metres
        self.maps: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # point map, normals, valid mask
        for k in self.frames:
            d = cv2.imread(str(seq / rows[k][1]), cv2.IMREAD_UNCHANGED).astype(np.float64) / depth_scale
            d[d > depth_max_m] = 0.0
            h, w = d.shape
            u, v = np.meshgrid(np.arange(w), np.arange(h))
            P = np.stack([(u - self.cx) / self.fx * d, (v - self.cy) / self.fy * d, d], -1)
            dx, dy = np.zeros_like(P), np.zeros_like(P)
            dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
            dy[1:-1] = P[2:] - P[:-2]
            n = np.cross(dx, dy)
            norm = np.linalg.norm(n, axis=-1)
            ok = (d > 0) & (norm > 0)
            ok[:, [0, -1]] = False
            ok[[0, -1]] = False
            ok[:, 1:-1] &= (d[:, 2:] > 0) & (d[:, :-2] > 0)
            ok[1:-1] &= (d[2:] > 0) & (d[:-2] > 0)
            n /= np.maximum(norm, 1e-12)[..., None]
            step = max(1, w // 160)
            sub = np.zeros_like(ok)
            sub[::step, ::step] = True
            self.points.append(P[sub & (d > 0)])
            self.maps.append((P, n, ok))

    def residuals(self, traj: Trajectory, gap: int, gate_m: float = 0.03) -> dict[tuple[int, int], np.ndarray]:
        """Inlier point-to-plane residuals (metres) of each pair ``(a, b)`` (indices into `frames`) with at least
        1000 of them; pairs whose frames the trajectory lacks (1 ms) are left out."""
        j = np.clip(np.searchsorted(traj.timestamps_s, self.stamps), 1, len(traj) - 1)
        j = np.where(np.abs(traj.timestamps_s[j - 1] - self.stamps) < np.abs(traj.timestamps_s[j] - self.stamps),
                     j - 1, j)
        have = np.abs(traj.timestamps_s[j] - self.stamps) <= 1e-3
        out = {}
        for a in range(len(self.frames)):
            for b in range(len(self.frames)):
                if self.frames[b] - self.frames[a] < gap or not (have[a] and have[b]):
                    continue
                T = np.linalg.inv(traj.T_world_cam[j[b]]) @ traj.T_world_cam[j[a]]
                P_b, n_b, ok_b = self.maps[b]
                q = self.points[a] @ T[:3, :3].T + T[:3, 3]
                q = q[q[:, 2] > 0.1]
                ui = np.rint(q[:, 0] / q[:, 2] * self.fx + self.cx).astype(int)
                vi = np.rint(q[:, 1] / q[:, 2] * self.fy + self.cy).astype(int)
                m = (ui >= 0) & (ui < ok_b.shape[1]) & (vi >= 0) & (vi < ok_b.shape[0])
                q, ui, vi = q[m], ui[m], vi[m]
                m = ok_b[vi, ui]
                q, ui, vi = q[m], ui[m], vi[m]
                r = np.einsum("ij,ij->i", q - P_b[vi, ui], n_b[vi, ui])
                r = r[np.abs(r) < gate_m]
                if r.size >= 1000:
                    out[(a, b)] = r
        return out


def summary(res: dict[tuple[int, int], np.ndarray], pairs: list[tuple[int, int]]) -> dict[str, float]:
    """RMS and median |residual| (mm), median per-pair RMS (mm) and inlier count over ``pairs``."""
    r = np.concatenate([res[p] for p in pairs])
    return {"pairs": len(pairs), "rms_mm": float(np.sqrt(np.mean(r**2)) * 1e3),
            "median_abs_mm": float(np.median(np.abs(r)) * 1e3),
            "pair_rms_median_mm": float(np.median([np.sqrt(np.mean(res[p] ** 2)) for p in pairs]) * 1e3),
            "inliers": int(r.size)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("trajectories", type=Path, nargs="+", help="TUM files (the first is the reference of 'beats')")
    ap.add_argument("--report", type=Path, help="a run's report.json: leave out its repeated_frames")
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--gap", type=int, default=60, help="least frames between the two frames of a pair")
    ap.add_argument("--gate-m", type=float, default=0.03)
    ap.add_argument("--out", type=Path, help="also write the numbers as JSON")
    a = ap.parse_args(argv)
    skip = set(json.loads(a.report.read_text())["repeated_frames"]["frames"]) if a.report else set()
    frames = DepthFrames(a.sequence, a.stride, skip)
    res = {str(p): frames.residuals(read_tum(p), a.gap, a.gate_m) for p in a.trajectories}
    pairs = sorted(set.intersection(*(set(r) for r in res.values())))
    if not pairs:
        print("no pair is scored by every trajectory", file=sys.stderr)
        return 1
    first = str(a.trajectories[0])
    table = {}
    for name, r in res.items():
        s = summary(r, pairs)
        s["beats_first"] = float(np.mean([np.mean(r[p] ** 2) < np.mean(res[first][p] ** 2) for p in pairs]))
        table[name] = s
        print(f"{name}: rms {s['rms_mm']:.3f} mm, median |r| {s['median_abs_mm']:.3f} mm, pair rms median "
              f"{s['pair_rms_median_mm']:.3f} mm, {s['inliers']} inliers, beats the first on "
              f"{100 * s['beats_first']:.0f} % of {s['pairs']} pairs")
    if a.out:
        a.out.write_text(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
