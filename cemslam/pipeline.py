"""The run: TUM folder -> front end (frame-to-frame and keyframe-to-frame) -> pose graph -> outputs.

This is the only module that knows both the front end and the back end.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cemslam import __version__
from cemslam.backend.depth_fusion import KeyframeDepthFuser
from cemslam.backend.loop_closure import LoopClosure, LoopClosureDetector
from cemslam.backend.pose_graph import PoseGraph
from cemslam.config import Config, config_to_toml
from cemslam.datasets import TumSequence
from cemslam.errors import CemslamError
from cemslam.frontend.flow_classical import ClassicalFlow
from cemslam.frontend.odometry import Odometry, PreparedFrame, RgbdOdometry, make_flow
from cemslam.lie import rotation_angle_deg, se3_inv
from cemslam.metrics import ate, evaluate
from cemslam.report import markdown_report, plot_top_view, write_json
from cemslam.trajectory import Trajectory, read_tum, write_tum

log = logging.getLogger(__name__)

OUTPUT_FILES = {
    "trajectory_raw.tum": "chained frame-to-frame front-end motions (TUM: timestamp tx ty tz qx qy qz qw, T_world_cam)",
    "trajectory_optimized.tum": "pose-graph optimized trajectory (TUM, T_world_cam)",
    "report.json": "metrics, timing and statistics, machine-readable",
    "report.md": "this summary",
    "trajectory.png": "top view of raw, optimized and ground-truth positions",
    "config.toml": "the resolved configuration of the run",
}


@dataclass
class Edge:
    """A relative-motion measurement between two frames."""

    i: int
    j: int
    odometry: Odometry
    kind: str


@dataclass
class RunResult:
    """What `run_sequence` produced."""

    out_dir: Path
    raw: Trajectory
    optimized: Trajectory
    report: dict[str, Any]
    files: list[Path] = field(default_factory=list)


def _motion_size(T: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])


class Tracker:
    """Streams frames through the front end and builds the pose graph (raw chain + keyframe edges).

    Holds only the previous frame and the current keyframe in memory.
    """

    def __init__(self, config: Config) -> None:
        self.config = config
        self.odometry = RgbdOdometry(config.frontend)
        self.graph = PoseGraph(config.backend)
        self.timestamps_s: list[float] = []
        self.T_world_raw: list[np.ndarray] = []
        self.T_world_est: list[np.ndarray] = []
        self.edges: list[Edge] = []
        self.keyframe_indices: list[int] = []
        self.failures = 0
        self.loop_detector = LoopClosureDetector(config.loops) if config.loops.enabled else None
        self.loops: list[LoopClosure] = []
        self._loop_flow: ClassicalFlow | None = None
        self._recent: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque(
            maxlen=max(1, config.depth_fusion.max_neighbours))  # (depth_m, T_world_cam estimate) of past frames
        self._prev: PreparedFrame | None = None
        self._kf: PreparedFrame | None = None
        self._T_kf_prev = np.eye(4)
        self._motion = np.eye(4)

    def add_frame(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, timestamp_s: float) -> None:
        """Track one frame (full resolution arrays, see `RgbdOdometry.prepare`)."""
        cur = self.odometry.prepare(rgb, depth_m, intrinsics, len(self.timestamps_s), timestamp_s)
        self.add_prepared(cur)

    def add_prepared(self, cur: PreparedFrame, flow_from_prev: np.ndarray | None = None) -> None:
        """Track one prepared frame.

        Args:
            cur: the frame (its ``index`` must be the number of frames added so far).
            flow_from_prev: (h, w, 2) pixels, flow from the previous frame, if already computed.
        """
        i = len(self.timestamps_s)
        if cur.index != i:
            raise ValueError(f"frames must be added in order: expected index {i}, got {cur.index}")
        self.timestamps_s.append(cur.timestamp_s)
        if self._prev is None:
            self.T_world_raw.append(np.eye(4))
            self.T_world_est.append(np.eye(4))
            self.graph.add_pose(0, np.eye(4))
            self.graph.add_prior(0, np.eye(4))
            self._prev = self._kf = cur
            self.keyframe_indices.append(0)
            if self.loop_detector is not None:
                self.loop_detector.add_keyframe(0, cur.gray, cur.depth_m, cur.intrinsics)
            return
        kcfg = self.config.keyframes
        if flow_from_prev is None:
            odo = self.odometry.track(self._prev, cur, self._motion)
        else:
            odo = self.odometry.track_with_flow(self._prev, cur, flow_from_prev, self._motion)
        if not odo.quality.ok:
            self.failures += 1
            log.warning("frame %d: frame-to-frame tracking failed (%s); using the motion model", i, odo.quality.reason)
        self.edges.append(Edge(i - 1, i, odo, "odometry"))
        self.T_world_raw.append(self.T_world_raw[-1] @ odo.T_ref_cur)
        kf = self._kf if self._kf is not None else self._prev
        kf_idx = kf.index
        T_kf_cur = self._T_kf_prev @ odo.T_ref_cur
        kf_inliers = odo.quality.inlier_ratio
        if kcfg.enabled and kf_idx != i - 1:
            if kcfg.use_flow:
                kodo = self.odometry.track(kf, cur, T_kf_cur)
            else:
                kodo = self.odometry.refine(kf, cur, T_kf_cur)
            kf_inliers = kodo.quality.inlier_ratio
            if kodo.quality.ok:
                self.edges.append(Edge(kf_idx, i, kodo, "keyframe"))
                T_kf_cur = kodo.T_ref_cur
            else:
                log.info("frame %d: keyframe tracking from %d failed (%s)", i, kf_idx, kodo.quality.reason)
        T_world_cur = self.T_world_est[kf_idx] @ T_kf_cur
        self.T_world_est.append(T_world_cur)
        self.graph.add_pose(i, T_world_cur)
        for e in self.edges[-2:]:
            if e.j == i:
                scale = self.config.keyframes.cov_scale if e.kind == "keyframe" else 1.0
                self.graph.add_between(e.i, e.j, e.odometry.T_ref_cur, e.odometry.cov_v_omega * scale, kind=e.kind)
        self._motion = odo.T_ref_cur if odo.quality.ok else self._motion
        dist, ang = _motion_size(T_kf_cur)
        if (not kcfg.enabled or dist > kcfg.max_translation_m or ang > kcfg.max_rotation_deg
                or i - kf_idx >= kcfg.max_frames or kf_inliers < kcfg.min_inlier_ratio):
            raw_depth = cur.depth_m
            cur = self._new_keyframe(cur)
            self._recent.append((raw_depth, T_world_cur))
        else:
            self._T_kf_prev = T_kf_cur
            self._recent.append((cur.depth_m, T_world_cur))
        self._prev = cur

    def _fuse_keyframe_depth(self, cur: PreparedFrame) -> PreparedFrame:
        """``cur`` with its depth fused from the preceding frames (poses from the current estimates)."""
        fcfg = self.config.depth_fusion
        if not fcfg.enabled or not self._recent:
            return cur
        fuser = KeyframeDepthFuser(cur.depth_m, cur.intrinsics, fcfg)
        T_world_kf = self.T_world_est[cur.index]
        for depth, T_world_nb in reversed(self._recent):
            fuser.add(depth, se3_inv(T_world_kf) @ T_world_nb)
        fused, _ = fuser.fused()
        return self.odometry.prepare_working(cur.gray, fused, cur.intrinsics, cur.index, cur.timestamp_s, cur.rgb)

    def _new_keyframe(self, cur: PreparedFrame) -> PreparedFrame:
        """Make ``cur`` the keyframe (depth fused from its predecessors); update the incremental solution.

        Returns the keyframe as it will be tracked from (with fused depth).
        """
        i = cur.index
        cur = self._fuse_keyframe_depth(cur)
        self._kf = cur
        self._T_kf_prev = np.eye(4)
        self.keyframe_indices.append(i)
        incremental = self.config.backend.incremental
        if incremental:
            self.graph.update_incremental()
            self.T_world_est[i] = self.graph.incremental_pose(i)
        if self.loop_detector is None:
            return cur
        record = self.loop_detector.add_keyframe(i, cur.gray, cur.depth_m, cur.intrinsics)
        estimates = {k: (self.graph.incremental_pose(k) if incremental else self.T_world_est[k])
                     for k in self.keyframe_indices}
        closures = [c for c in (self._refine_loop(c, cur) for c in self.loop_detector.detect(record, estimates))
                    if c is not None]
        for c in closures:
            self.graph.add_between(c.i, c.j, c.T_i_j, c.cov_v_omega, kind="loop",
                                   robust=self.config.loop_refinement.robust)
            self.loops.append(c)
        if closures and incremental:
            self.graph.update_incremental()
            self.T_world_est[i] = self.graph.incremental_pose(i)
        return cur

    def _refine_loop(self, closure: LoopClosure, cur: PreparedFrame) -> LoopClosure | None:
        """Dense verification of a feature-based (PnP) closure with the front end, started from its pose.

        Returns the closure with the front end's pose and covariance, or None when the dense estimate fails
        or disagrees with the PnP pose by more than ``loop_refinement.max_disagreement_m`` / ``_deg``.
        """
        if not self.config.loop_refinement.enabled or self.loop_detector is None:
            return closure
        rec = self.loop_detector.keyframes[closure.i]
        old = self.odometry.prepare_working(rec.gray, rec.depth_m, rec.intrinsics, closure.i)
        # Loop verification always uses the classical flow: stored keyframes keep grey and depth only.
        if self._loop_flow is None:
            self._loop_flow = ClassicalFlow(self.config.frontend.flow)
        res = self.odometry.track_with_flow(old, cur, self._loop_flow(old.gray, cur.gray), closure.T_i_j)
        if not res.quality.ok or res.quality.inlier_ratio < self.config.loop_refinement.min_inlier_ratio:
            log.debug("loop %d-%d rejected by dense verification: %s (inliers %.2f)", closure.i, closure.j,
                      res.quality.reason or "low inlier ratio", res.quality.inlier_ratio)
            return None
        dist, ang = _motion_size(se3_inv(closure.T_i_j) @ res.T_ref_cur)
        max_t = self.config.loop_refinement.max_disagreement_m
        max_r = self.config.loop_refinement.max_disagreement_deg
        if dist > max_t or ang > max_r:
            log.debug("loop %d-%d rejected: dense and PnP poses differ by %.3f m, %.2f deg", closure.i, closure.j,
                      dist, ang)
            return None
        log.info("loop closure %d <-> %d accepted (PnP %d inliers; dense inliers %.2f, moved %.3f m %.2f deg)",
                 closure.i, closure.j, closure.n_inliers, res.quality.inlier_ratio, dist, ang)
        return dataclasses.replace(closure, T_i_j=res.T_ref_cur,
                                   cov_v_omega=res.cov_v_omega * self.config.loop_refinement.cov_scale)

    def finish(self) -> dict[int, np.ndarray]:
        """Final optimisation: batch LM over the full graph, or the ISAM2 estimate."""
        if self.config.backend.final_batch or not self.config.backend.incremental:
            return self.graph.optimize()
        self.graph.update_incremental()
        return self.graph.incremental_estimate()


_END = object()


def prepared_stream(
    seq: TumSequence, odometry: RgbdOdometry, intrinsics: np.ndarray, prefetch: int
) -> Iterator[tuple[PreparedFrame, np.ndarray | None]]:
    """Yield ``(prepared frame, flow from the previous frame or None)`` for every frame of ``seq``.

    With ``prefetch > 0`` a worker thread reads, prepares and computes the flow of up to ``prefetch``
    frames ahead (OpenCV releases the GIL, so this uses a second core while the main thread solves).
    Errors in the worker (e.g. an unreadable image) are re-raised here, in order.
    """
    flow = make_flow(odometry.config)

    def produce() -> Iterator[tuple[PreparedFrame, np.ndarray | None]]:
        prev: PreparedFrame | None = None
        for frame in seq:
            cur = odometry.prepare(frame.rgb, frame.depth_m, intrinsics, frame.index, frame.timestamp_s)
            yield cur, (flow(prev, cur) if prev is not None else None)
            prev = cur

    if prefetch <= 0:
        yield from produce()
        return
    q: queue.Queue[Any] = queue.Queue(maxsize=prefetch)
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in produce():
                if not put(item):
                    return
            put(_END)
        except BaseException as e:  # noqa: BLE001 (handed to the consumer, which re-raises it)
            put(e)

    worker = threading.Thread(target=work, name="cemslam-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        worker.join(timeout=5.0)


def apply_runtime(config: Config) -> None:
    """Apply `RuntimeConfig` (thread counts) to torch and OpenCV."""
    import cv2
    import torch

    torch.set_num_threads(config.runtime.torch_threads)
    cv2.setNumThreads(config.runtime.opencv_threads)


def _frontend_name(config: Config) -> str:
    fc = config.frontend
    flow = f"DIS {fc.flow.preset}" if fc.flow_source == "classical" else f"CeMNet Net_OF ({fc.checkpoint or 'bundled'})"
    refine = " + photometric/depth refinement" if fc.photometric_iterations > 0 else ""
    return f"{fc.flow_source}: {flow} flow -> motion-field IRLS{refine}"


def _atomic_outputs(out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=".cemslam-partial-", dir=out_dir))


def write_fused_map(seq: TumSequence, optimized: Trajectory, config: Config, path: Path) -> Path:
    """Fuse every ``map.frame_stride``-th frame with its optimized pose into a mesh or point cloud (.ply)."""
    from cemslam.backend.mapping import integrate_tsdf, point_cloud, write_map

    mc = config.map
    K = seq.intrinsics

    def frames() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for i in range(0, len(seq), mc.frame_stride):
            f = seq.frame(i)
            yield f.rgb, f.depth_m, optimized.T_world_cam[i]

    if mc.kind == "mesh":
        geometry = integrate_tsdf(frames(), K.as_array(), K.width, K.height, voxel_m=mc.voxel_m,
                                  sdf_trunc_m=4 * mc.voxel_m, depth_trunc_m=mc.depth_trunc_m)
    else:
        geometry = point_cloud(frames(), K.as_array(), K.width, K.height, voxel_m=mc.voxel_m,
                               depth_trunc_m=mc.depth_trunc_m)
    return write_map(path, geometry)


def run_sequence(
    sequence_dir: Path | str,
    out_dir: Path | str,
    config: Config,
    progress: Callable[[int], Any] | None = None,
    map_path: Path | str | None = None,
) -> RunResult:
    """Run the whole pipeline on a TUM RGB-D folder and write every output to ``out_dir``.

    Files are first written to a hidden staging folder inside ``out_dir`` and moved into place only
    when everything has succeeded, so a failed run leaves no partial outputs.

    Args:
        map_path: also write a fused map (``.ply``, see `MapConfig`) with the optimized poses.
        progress: optional callable that receives the number of frames (``total``) and returns an object
            with ``update(n)`` and ``close()`` (e.g. ``lambda total: tqdm(total=total)``).

    Raises:
        CemslamError: bad input (see `TumSequence`), or an empty sequence.
    """
    sequence_dir, out_dir = Path(sequence_dir), Path(out_dir)
    apply_runtime(config)
    seq = TumSequence(sequence_dir, config.dataset)
    K = seq.intrinsics.as_array()
    n = len(seq)
    if n < 2:
        raise CemslamError(f"{sequence_dir}: need at least 2 frames, found {n}")
    gt = read_tum(seq.groundtruth_path) if seq.groundtruth_path is not None else None
    log.info("running on %s: %d frames, intrinsics fx=%.2f fy=%.2f cx=%.2f cy=%.2f", sequence_dir, n, *K)
    tracker = Tracker(config)
    bar = progress(n) if progress is not None else None
    t0 = time.perf_counter()
    try:
        for cur, flow in prepared_stream(seq, tracker.odometry, K, config.runtime.prefetch_frames):
            tracker.add_prepared(cur, flow)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    t_front = time.perf_counter() - t0
    optimized_dict = tracker.finish()
    t_total = time.perf_counter() - t0
    ts = np.asarray(tracker.timestamps_s)
    raw = Trajectory(ts, np.stack(tracker.T_world_raw))
    optimized = Trajectory(ts, np.stack([optimized_dict[i] for i in range(n)]))
    quality = [e.odometry.quality for e in tracker.edges if e.kind == "odometry"]
    marginals = []
    if config.output.keyframe_marginals and (config.backend.final_batch or not config.backend.incremental):
        for k in tracker.keyframe_indices:
            sig = np.sqrt(np.clip(np.diag(tracker.graph.marginal_covariance(k)), 0.0, None))
            marginals.append({"frame": k, "sigma_trans_m": sig[:3].tolist(), "sigma_rot_deg": np.degrees(sig[3:]).tolist()})
    stats = tracker.graph.last_stats
    report: dict[str, Any] = {
        "cemslam_version": __version__,
        "sequence": str(sequence_dir),
        "n_frames": n,
        "keyframes": len(tracker.keyframe_indices),
        "timing": {
            "total_s": t_total,
            "frontend_s": t_front,
            "backend_s": t_total - t_front,
            "fps": n / t_total,
            "note": "wall clock of the whole run (reading, front end, pose graph), excluding evaluation and writing",
        },
        "frontend": {
            "name": _frontend_name(config),
            "failures": tracker.failures,
            "mean_inlier_ratio": float(np.mean([q.inlier_ratio for q in quality])),
            "mean_iterations": float(np.mean([q.iterations for q in quality])),
            "mean_rms_residual_px": float(np.nanmean([q.rms_residual_px for q in quality])),
            "keyframe_edges": sum(e.kind == "keyframe" for e in tracker.edges),
        },
        "backend": {k: v for k, v in stats.items()},
        "keyframe_marginals": marginals,
        "loop_closures": [
            {"i": c.i, "j": c.j, "n_inliers": c.n_inliers, "inlier_ratio": c.inlier_ratio,
             "rms_reproj_px": c.rms_reproj_px, "appearance_score": c.appearance_score}
            for c in tracker.loops
        ],
        "metrics": None,
        "files": dict(OUTPUT_FILES),
    }
    stage = _atomic_outputs(out_dir)
    try:
        write_tum(stage / "trajectory_raw.tum", raw, header="cemslam raw front-end trajectory, T_world_cam")
        write_tum(stage / "trajectory_optimized.tum", optimized, header="cemslam optimized trajectory, T_world_cam")
        (stage / "config.toml").write_text(config_to_toml(config))
        T_align = None
        if gt is not None:
            ec = config.eval
            report["metrics"] = {
                "raw": evaluate(raw, gt, align=ec.align, max_diff_s=ec.max_diff_s),
                "optimized": evaluate(optimized, gt, align=ec.align, max_diff_s=ec.max_diff_s),
            }
            T_align = ate(optimized, gt, align=ec.align, max_diff_s=ec.max_diff_s).T_gt_est_alignment
        if config.output.plot:
            plot_top_view(stage / "trajectory.png", raw, optimized, gt, T_align)
        else:
            report["files"].pop("trajectory.png")
        write_json(stage / "report.json", report)
        (stage / "report.md").write_text(markdown_report(report))
        files = []
        for name in report["files"]:
            os.replace(stage / name, out_dir / name)
            files.append(out_dir / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    if map_path is not None:
        files.append(write_fused_map(seq, optimized, config, Path(map_path)))
        log.info("map written to %s", map_path)
    return RunResult(out_dir, raw, optimized, report, files)
