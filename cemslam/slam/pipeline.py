"""The run: TUM folder -> front end (frame-to-frame and keyframe-to-frame) -> pose graph -> outputs.

This is the only module that knows both the front end and the back end.
"""

from __future__ import annotations

import array
import collections
import dataclasses
import logging
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, MutableSequence, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cemslam import __version__
from cemslam.backend.depth_fusion import KeyframeDepthFuser
from cemslam.backend.loop_closure import LoopClosure, LoopClosureDetector
from cemslam.backend.model_tracking import KeyframeModel, ModelAlignment
from cemslam.backend.pose_graph import PoseGraph
from cemslam.config import Config, config_to_toml
from cemslam.errors import CemslamError, OutputError, TrajectoryError
from cemslam.evaluation.metrics import ate, evaluate
from cemslam.evaluation.report import markdown_report, plot_top_view, write_json
from cemslam.frontend.flow_classical import ClassicalFlow
from cemslam.frontend.odometry import (
    Odometry,
    PreparedFrame,
    RgbdOdometry,
    TrackingQuality,
    make_flow,
    working_factor,
)
from cemslam.frontend.odometry_open3d import OPEN3D_SOURCES, Open3dOdometry
from cemslam.geometry.lie import rotation_angle_deg, se3_inv
from cemslam.geometry.trajectory import PoseBuffer, Trajectory, read_tum, write_tum
from cemslam.io.tum import Frame, TumSequence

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


FrontEnd = RgbdOdometry | Open3dOdometry
"""What the `Tracker` tracks with: ``prepare``, ``prepare_working``, ``track``, ``track_with_flow``, ``refine``."""

FrameLoader = Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""Re-reads tracker frame ``k``: ``(rgb (H, W, 3) uint8, depth_m (H, W) float32 metres, intrinsics (4,))`` at
full resolution (for dense loop verification of keyframes whose images the loop detector dropped)."""


def make_odometry(config: Config) -> FrontEnd:
    """The front end of ``config.frontend.flow_source``: ours (classical, cemnet, ...) or an Open3D peer."""
    if config.frontend.flow_source in OPEN3D_SOURCES:
        return Open3dOdometry(config.frontend, config.open3d)
    return RgbdOdometry(config.frontend)


class EdgeLog:
    """The tracker's front-end edges: the most recent ``window`` in full, running statistics of all.

    Iterating, ``len`` and indexing (``log[-2:]``) see the recent edges only, so memory does not grow with
    the run; `count` and `summary` cover every edge ever added.
    """

    def __init__(self, window: int = 1000) -> None:
        self._recent: collections.deque[Edge] = collections.deque(maxlen=max(2, window))
        self._counts: collections.Counter[str] = collections.Counter()
        self._sums: dict[str, np.ndarray] = {}  # kind -> [n, inlier sum, iteration sum, rms sum, rms n]

    def append(self, edge: Edge) -> None:
        self._recent.append(edge)
        self._counts[edge.kind] += 1
        q = edge.odometry.quality
        acc = self._sums.setdefault(edge.kind, np.zeros(5))
        rms_ok = bool(np.isfinite(q.rms_residual_px))
        acc += (1.0, q.inlier_ratio if np.isfinite(q.inlier_ratio) else 0.0, q.iterations,
                q.rms_residual_px if rms_ok else 0.0, float(rms_ok))

    def __iter__(self) -> Iterator[Edge]:
        return iter(self._recent)

    def __len__(self) -> int:
        return len(self._recent)

    def __getitem__(self, k: int | slice) -> Any:
        return list(self._recent)[k]

    def drop_recent(self) -> None:
        """Forget the recent edges (the counts and `summary` stay): the end of tracking."""
        self._recent.clear()

    def count(self, kind: str) -> int:
        """Edges of ``kind`` added so far."""
        return self._counts[kind]

    def summary(self, kind: str = "odometry") -> dict[str, float]:
        """Means over every edge of ``kind``: ``mean_inlier_ratio``, ``mean_iterations``, ``mean_rms_residual_px``."""
        n, inl, its, rms, n_rms = self._sums.get(kind, np.zeros(5))
        nan = float("nan")
        return {"mean_inlier_ratio": inl / n if n else nan, "mean_iterations": its / n if n else nan,
                "mean_rms_residual_px": rms / n_rms if n_rms else nan}


def _motion_size(T: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])


def _finite(odo: Odometry) -> bool:
    """True when the estimate and its covariance hold no NaN or inf (nothing non-finite enters the graph)."""
    return bool(np.all(np.isfinite(odo.T_ref_cur)) and np.all(np.isfinite(odo.cov_v_omega)))


class Tracker:
    """Streams frames through the front end and builds the pose graph (raw chain + keyframe edges).

    Holds only the previous frame and the current keyframe in memory; per frame it keeps its timestamp and
    poses, the pose graph its measurements (compactly, see `PoseGraphConfig.marginalize_frames`), the loop
    detector features of its keyframes (images of the recent ones only, given a ``frame_loader``).
    """

    EDGE_WINDOW = 1000
    """Front-end edges kept in full (`EdgeLog`); the report's statistics cover all of them."""

    def __init__(self, config: Config, frame_loader: FrameLoader | None = None, image_width: int | None = None
                 ) -> None:
        """Args: config; frame_loader (re-reads frame k for loop verification); image_width: the sequence's
        image width in pixels, if known (the keyframe model is then not even set up when its working width is
        below ``model.min_width``, saving Open3D's import)."""
        self.config = config
        self.odometry = make_odometry(config)
        self.graph = PoseGraph(config.backend)
        self.frame_loader = frame_loader
        self.timestamps_s = array.array("d")  # per frame, seconds (8 bytes each, not a float object)
        self.T_world_raw = PoseBuffer()  # per frame: chained front-end motions
        self.T_world_est = PoseBuffer()  # per frame: the online estimate (keyframe pose x tracking)
        self.edges = EdgeLog(self.EDGE_WINDOW)
        self.keyframe_indices: list[int] = []
        self.failures = 0
        self.gaps: list[dict[str, Any]] = []
        """Tracking gaps: ``{"first_frame", "last_frame", "reason"}`` (frame indices of this tracker, whose
        poses came from the bridging factor)."""
        self._lost = False
        # Without a loader the detector keeps every keyframe image (dense verification needs them).
        loops_cfg = config.loops if frame_loader is not None else dataclasses.replace(config.loops, keep_images=0)
        self.loop_detector = LoopClosureDetector(loops_cfg) if config.loops.enabled else None
        self.loops: list[LoopClosure] = []
        self._kf_since_closure = 1 << 30  # keyframes since the last one that closed a loop
        self._loop_flow: ClassicalFlow | None = None
        self.model_skipped: str | None = None
        use_model = config.model.enabled and (
            image_width is None
            or self._model_fits(image_width // working_factor(image_width, config.frontend.max_width)))
        self.model = KeyframeModel(config.model) if use_model else None
        self._model_last: tuple[int, np.ndarray] | None = None  # (keyframe, pose it was fused at)
        self._model_report: dict[str, Any] | None = None  # kept when `release_tracking_state` frees the model
        self._released = False  # `release_tracking_state` was called
        self.model_alignments = 0
        self.model_rejects: collections.Counter[str] = collections.Counter()
        self.model_frame_alignments = 0  # non-keyframes aligned (model.every_frame)
        self.model_frame_rejects: collections.Counter[str] = collections.Counter()
        self._recent: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque(
            maxlen=max(1, config.depth_fusion.max_neighbours))  # (depth_m, T_world_cam estimate) of past frames
        self.dynamic_masks: dict[int, tuple[tuple[int, int], np.ndarray]] = {}
        """Per frame index, the front end's mask of moving pixels (``cemnet2``) as ``(shape, packed bits)``, kept for
        every ``map.frame_stride``-th frame (the ones the map fuses); see `dynamic_mask`. Keyframe depth fusion
        uses the mask carried by the frame itself."""
        self._prev: PreparedFrame | None = None
        self._kf: PreparedFrame | None = None
        self._T_kf_prev = np.eye(4)
        self._motion = np.eye(4)

    def dynamic_mask(self, i: int) -> np.ndarray | None:
        """(h, w) bool mask of frame ``i``'s moving pixels at working resolution, or None (none segmented)."""
        item = self.dynamic_masks.get(i)
        if item is None:
            return None
        shape, bits = item
        return np.unpackbits(bits, count=shape[0] * shape[1]).reshape(shape).astype(bool)

    def add_frame(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, timestamp_s: float) -> None:
        """Track one frame (full resolution arrays, see `RgbdOdometry.prepare`)."""
        cur = self.odometry.prepare(rgb, depth_m, intrinsics, len(self.timestamps_s), timestamp_s)
        self.add_prepared(cur)

    def add_prepared(self, cur: PreparedFrame, flow_from_prev: np.ndarray | None = None) -> None:
        """Track one prepared frame.

        Args:
            cur: the frame (its ``index`` must be the number of frames added so far).
            flow_from_prev: (h, w, 2) pixels, flow from the previous frame, if already computed (or, from the
                ``cemnet2`` flow source, ``(flow, dynamic mask of the previous frame (h, w) bool)``).
        """
        if self._released:
            raise RuntimeError("the tracking state was released (finish): no frame can be added any more")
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
                self.loop_detector.add_keyframe(0, cur.gray, cur.depth_m, cur.intrinsics, np.eye(4))
            return
        kcfg = self.config.keyframes
        lost = self._untrackable(self._prev, cur)
        if lost is None:
            try:
                if flow_from_prev is None:
                    odo = self.odometry.track(self._prev, cur, self._motion)
                else:
                    flow, dyn = flow_from_prev if isinstance(flow_from_prev, tuple) else (flow_from_prev, None)
                    odo = self.odometry.track_with_flow(self._prev, cur, flow, self._motion, dynamic_mask=dyn)
            except np.linalg.LinAlgError as e:  # a singular system in the front end is a failed pair too
                lost = f"front end: {e}"
            else:
                if odo.quality.ok and not _finite(odo):
                    odo.quality.ok, odo.quality.reason = False, "non-finite estimate"
                lost = None if odo.quality.ok else odo.quality.reason
        if lost is not None:
            self._bridge(cur, lost)
            return
        if self._lost:
            self._reanchor(i)
        self.edges.append(Edge(i - 1, i, odo, "odometry"))
        if odo.dynamic_mask is not None:
            cur.dynamic_mask = odo.dynamic_mask
            if i % self.config.map.frame_stride == 0:  # only the frames the map fuses need it later
                self.dynamic_masks[i] = (odo.dynamic_mask.shape, np.packbits(odo.dynamic_mask))
        self.T_world_raw.append(self.T_world_raw[-1] @ odo.T_ref_cur)
        kf = self._kf if self._kf is not None else self._prev
        kf_idx = kf.index
        T_kf_cur = self._T_kf_prev @ odo.T_ref_cur
        kf_inliers = odo.quality.inlier_ratio
        if kcfg.enabled and kf_idx != i - 1:
            try:
                if kcfg.use_flow:
                    kodo = self.odometry.track(kf, cur, T_kf_cur)
                else:
                    kodo = self.odometry.refine(kf, cur, T_kf_cur)
            except np.linalg.LinAlgError as e:
                kodo = Odometry(T_kf_cur, np.eye(6), TrackingQuality(reason=f"front end: {e}"))
            kf_inliers = kodo.quality.inlier_ratio
            if kodo.quality.ok and _finite(kodo):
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
        self._motion = odo.T_ref_cur
        dist, ang = _motion_size(T_kf_cur)
        if (not kcfg.enabled or dist > kcfg.max_translation_m or ang > kcfg.max_rotation_deg
                or i - kf_idx >= kcfg.max_frames or kf_inliers < kcfg.min_inlier_ratio):
            raw_depth = _static_depth(cur.depth_m, cur.dynamic_mask)
            cur = self._new_keyframe(cur)
            self._recent.append((raw_depth, T_world_cur))
        else:
            self._T_kf_prev = T_kf_cur
            self._recent.append((_static_depth(cur.depth_m, cur.dynamic_mask), T_world_cur))
            if self.config.model.every_frame:
                self._align_frame_to_model(cur, kf_idx)
        self._prev = cur

    def _untrackable(self, ref: PreparedFrame, cur: PreparedFrame) -> str | None:
        """Why the pair cannot be tracked before trying (a uniform, e.g. all-black, image), else None."""
        min_std = self.config.tracking_loss.min_image_std
        for name, f in (("reference", ref), ("current", cur)):
            std = float(np.std(f.gray))
            if not std >= min_std:
                return f"{name} image {f.index} is uniform (grey std {std:.2f} < {min_std})"
        return None

    def _bridge(self, cur: PreparedFrame, reason: str) -> None:
        """Give the lost frame ``cur`` a pose from a weak factor (see `TrackingLossConfig`); open or extend a gap."""
        i = cur.index
        tl = self.config.tracking_loss
        self.failures += 1
        T = self._motion.copy() if tl.bridge == "constant_velocity" else np.eye(4)
        sig = np.array([tl.sigma_trans_m] * 3 + [np.radians(tl.sigma_rot_deg)] * 3)
        odo = Odometry(T, np.diag(sig**2), TrackingQuality(reason=reason))
        self.edges.append(Edge(i - 1, i, odo, "bridge"))
        self.T_world_raw.append(self.T_world_raw[-1] @ T)
        T_world_cur = self.T_world_est[-1] @ T
        self.T_world_est.append(T_world_cur)
        self.graph.add_pose(i, T_world_cur)
        self.graph.add_between(i - 1, i, T, odo.cov_v_omega, kind="bridge")
        if self._lost:
            self.gaps[-1]["last_frame"] = i
            log.info("frame %d: still lost (%s)", i, reason)
        else:
            self.gaps.append({"first_frame": i, "last_frame": i, "reason": reason})
            log.warning("frame %d (t=%.3f s): tracking lost (%s); bridging with a weak %s factor until tracking "
                        "recovers", i, cur.timestamp_s, reason, tl.bridge.replace("_", " "))
        self._lost = True
        self._kf = None  # nothing is tracked from a keyframe before the gap
        self._recent.clear()
        self._prev = cur

    def _reanchor(self, i: int) -> None:
        """First good pair ``(i - 1, i)`` after a gap: frame ``i - 1`` becomes a keyframe (the new anchor)."""
        gap = self.gaps[-1]
        log.warning("frame %d: tracking recovered after a gap of %d frames (%d-%d); re-anchored at frame %d",
                    i, gap["last_frame"] - gap["first_frame"] + 1, gap["first_frame"], gap["last_frame"], i - 1)
        self._lost = False
        if self._prev is not None:
            self._prev = self._new_keyframe(self._prev)

    def _fuse_keyframe_depth(self, cur: PreparedFrame) -> PreparedFrame:
        """``cur`` with its depth fused from the preceding frames (poses from the current estimates)."""
        fcfg = self.config.depth_fusion
        dyn = cur.dynamic_mask
        if not fcfg.enabled or not self._recent:
            if dyn is None:
                return cur
            fused = _static_depth(cur.depth_m, dyn)  # moving objects take no part in keyframe tracking
        else:
            fuser = KeyframeDepthFuser(cur.depth_m, cur.intrinsics, fcfg, mask=dyn)
            T_world_kf = self.T_world_est[cur.index]
            for depth, T_world_nb in reversed(self._recent):
                fuser.add(depth, se3_inv(T_world_kf) @ T_world_nb)
            fused, _ = fuser.fused()
        kf = self.odometry.prepare_working(cur.gray, fused, cur.intrinsics, cur.index, cur.timestamp_s, cur.rgb)
        kf.dynamic_mask = dyn
        return kf

    def _new_keyframe(self, cur: PreparedFrame) -> PreparedFrame:
        """Make ``cur`` the keyframe (depth fused from its predecessors); update the incremental solution.

        Returns the keyframe as it will be tracked from (with fused depth).
        """
        i = cur.index
        cur = self._fuse_keyframe_depth(cur)
        self._kf = cur
        self._T_kf_prev = np.eye(4)
        self.keyframe_indices.append(i)
        self.graph.add_keyframe(i)  # the frames since the previous keyframe become one factor (bounded memory)
        self._align_to_model(cur)
        incremental = self.config.backend.incremental
        if incremental:
            self.graph.update_incremental()
            self.T_world_est[i] = self.graph.incremental_pose(i)
        if self.loop_detector is None:
            return cur
        record = self.loop_detector.add_keyframe(i, cur.gray, cur.depth_m, cur.intrinsics, self.T_world_est[i])
        self._kf_since_closure += 1
        if self._kf_since_closure <= self.config.loops.min_keyframes_between_closures:
            return cur  # stored, but no search right after a closure (`loops.min_keyframes_between_closures`)
        # The gate's estimates: one ISAM2 calculateEstimate for the stored keyframes (not one query each).
        stored = self.loop_detector.keyframes
        estimates = (self.graph.incremental_poses(stored) if incremental
                     else {k: self.T_world_est[k] for k in stored})
        closures = [c for c in (self._refine_loop(c, cur) for c in self.loop_detector.detect(record, estimates))
                    if c is not None]
        if closures:
            self._kf_since_closure = 0
        for c in closures:
            self.graph.add_between(c.i, c.j, c.T_i_j, c.cov_v_omega, kind="loop",
                                   robust=self.config.loop_refinement.robust)
            self.loops.append(c)
        if closures and incremental:
            self.graph.update_incremental()
            self.T_world_est[i] = self.graph.incremental_pose(i)
        return cur

    def _align_to_model(self, kf: PreparedFrame) -> None:
        """Register keyframe ``kf`` to the model of the earlier keyframes; add a model factor; fuse it in.

        The prediction is the last integrated keyframe's model pose times the front end's motion since then.
        Consecutive model poses become between-factors (``kind="model"``) from that keyframe, which chain back
        to the model's poses (see `cemslam.backend.model_tracking`).
        """
        if self.model is None:
            return
        if not self._model_fits(kf.depth_m.shape[1]):  # (when the Tracker was not told the image width)
            self.model = None
            return
        i = kf.index
        depth = _static_depth(kf.depth_m, kf.dynamic_mask)
        if self._model_last is None:
            T_integrate = self.T_world_est[i]
        else:
            res, T_pred = self._model_factor(kf, depth)
            if res is not None:
                self.model_alignments += 1
                T_integrate = res.T_world_cam
            elif self.model.last_reject == "correction":
                self.model_rejects["correction"] += 1
                return  # the model disagrees with the front end: neither trust it nor fuse this keyframe
            else:
                self.model_rejects[self.model.last_reject or "?"] += 1
                T_integrate = T_pred  # the model sees too little of this frame (new ground): extend it
        self.model.integrate(depth, kf.intrinsics, T_integrate)
        self._model_last = (i, T_integrate)

    def _align_frame_to_model(self, cur: PreparedFrame, kf_idx: int) -> None:
        """Register a non-keyframe frame to the model (``model.every_frame``): a model factor from its keyframe.

        Only when the frame's keyframe is the model's last fused one (the factor stays inside the keyframe's
        segment of the pose graph); nothing is fused.
        """
        if self.model is None or self._model_last is None or self._model_last[0] != kf_idx:
            return
        res, _ = self._model_factor(cur, _static_depth(cur.depth_m, cur.dynamic_mask))
        if res is None:
            self.model_frame_rejects[self.model.last_reject or "?"] += 1
        else:
            self.model_frame_alignments += 1

    def _model_factor(self, frame: PreparedFrame, depth_m: np.ndarray) -> tuple[ModelAlignment | None, np.ndarray]:
        """Align ``frame`` (its static depth ``depth_m``, (h, w) metres) to the model, predicted from the model's
        last fused keyframe and the online estimates; on success add the model factor from that keyframe. Callers
        check that the model exists and has fused a keyframe.

        Returns:
            ``(alignment or None when rejected (see `KeyframeModel.last_reject`), predicted (4, 4) T_world_cam)``.
        """
        j, T_world_j = self._model_last
        T_pred = T_world_j @ se3_inv(self.T_world_est[j]) @ self.T_world_est[frame.index]
        res = self.model.align(depth_m, frame.intrinsics, T_pred)
        if res is not None:
            self.graph.add_between(j, frame.index, se3_inv(T_world_j) @ res.T_world_cam,
                                   self.config.model.covariance_v_omega(), kind="model")
        return res, T_pred

    def _model_fits(self, working_width: int) -> bool:
        """Whether the keyframe model is used at this working width (``model.min_width``); records why not."""
        if working_width >= self.config.model.min_width:
            return True
        self.model_skipped = f"working width {working_width} < model.min_width"
        log.info("keyframe model skipped: %s=%d", self.model_skipped, self.config.model.min_width)
        return False

    def model_report(self) -> dict[str, Any]:
        """What the keyframe model did (for ``report.json``): alignments, rejections, size."""
        if self._model_report is not None:  # (the model was freed by `release_tracking_state`)
            return self._model_report
        if self.model is None:
            return {"enabled": False, **({"skipped": self.model_skipped} if self.model_skipped else {})}
        return {"enabled": True, "voxel_m": self.config.model.voxel_m, "alignments": self.model_alignments,
                "rejected": dict(self.model_rejects), "keyframes_fused": self.model.n_integrated,
                "every_frame": self.config.model.every_frame, "frames_aligned": self.model_frame_alignments,
                "frames_rejected": dict(self.model_frame_rejects),
                "blocks": self.model.n_blocks, "restarts": self.model.n_restarts,
                "block_bytes": self.model.block_bytes}

    def _refine_loop(self, closure: LoopClosure, cur: PreparedFrame) -> LoopClosure | None:
        """Dense verification of a feature-based (PnP) closure with the front end, started from its pose.

        Returns the closure with the front end's pose and covariance, or None when the dense estimate fails
        or disagrees with the PnP pose by more than ``loop_refinement.max_disagreement_m`` / ``_deg``.
        """
        if not self.config.loop_refinement.enabled or self.loop_detector is None:
            return closure
        rec = self.loop_detector.keyframes[closure.i]
        if rec.gray is not None and rec.depth_m is not None:
            old = self.odometry.prepare_working(rec.gray, rec.depth_m, rec.intrinsics, closure.i)
        elif self.frame_loader is not None:  # its images were dropped (loops.keep_images): read it again
            old = self.odometry.prepare(*self.frame_loader(closure.i), closure.i)
        else:
            log.debug("loop %d-%d not verified densely: the keyframe's images are gone", closure.i, closure.j)
            return None
        if getattr(self.odometry, "uses_flow", True):
            # Loop verification always uses the classical flow: stored keyframes keep grey and depth only.
            if self._loop_flow is None:
                self._loop_flow = ClassicalFlow(self.config.loop_refinement.flow)
            res = self.odometry.track_with_flow(old, cur, self._loop_flow(old.gray, cur.gray), closure.T_i_j)
        else:
            res = self.odometry.track(old, cur, closure.T_i_j)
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
        """Final optimisation: batch LM over the full graph, or the ISAM2 estimate. Call once, after the last frame.

        What only tracking needs is freed first (`release_tracking_state`; with the batch, ISAM2 too), so the
        final optimisation and the evaluation reuse that memory instead of adding to the run's peak.
        """
        self.release_tracking_state()
        if self.config.backend.final_batch or not self.config.backend.incremental:
            self.graph.release_incremental()
            return self.graph.optimize()
        self.graph.update_incremental()
        estimate = self.graph.incremental_estimate()
        self.graph.release_incremental()
        return estimate

    def release_graph(self) -> None:
        """Free the pose graph (its `PoseGraph.last_stats` stay) and the online per-frame estimates, once the
        final optimum, its statistics and the marginals have been read (after `finish`)."""
        self.graph.release()
        self.T_world_est = PoseBuffer()

    def release_tracking_state(self) -> None:
        """Free what only tracking more frames needs: the loop detector's keyframe database, the previous frame
        and keyframe, the frames kept for depth fusion, the recent edges (their statistics stay) and the
        keyframe model (its report is kept for `model_report`). Poses, timestamps, the pose graph, the loop
        closures found, the tracking gaps and the dynamic masks stay. No frame may be added afterwards.
        """
        if self.model is not None:
            self._model_report = self.model_report()
            self.model = None
        self.loop_detector = None
        self._loop_flow = None
        self._recent.clear()
        self._prev = self._kf = None
        self.edges.drop_recent()
        self._released = True


_END = object()


def _frame_depth(frame: Frame, depth_fn: Callable[[np.ndarray], np.ndarray] | None) -> np.ndarray:
    """The frame's sensor depth, or ``depth_fn(rgb)`` (metres, (H, W)) for a frame read without depth."""
    if frame.depth_m is not None:
        return frame.depth_m
    if depth_fn is None:
        raise CemslamError(f"frame {frame.index}: no depth (dataset.rgb_only) and no depth predictor")
    return depth_fn(frame.rgb)


class TimedDepthPredictor:
    """`DepthPredictor` of ``mono_depth.checkpoint`` that also accumulates its wall-clock time."""

    def __init__(self, config: Config) -> None:
        from cemslam.frontend.depth_predictor import DepthPredictor

        self.predictor = DepthPredictor(config.mono_depth.checkpoint or None)
        self.n = 0
        self.total_s = 0.0

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) float32 metres predicted for (H, W, 3) uint8 RGB."""
        t0 = time.perf_counter()
        depth = self.predictor(rgb)
        self.total_s += time.perf_counter() - t0
        self.n += 1
        return depth

    def report(self) -> dict[str, Any]:
        """The ``depth`` section of a run report."""
        p = self.predictor
        return {"source": "predicted", "network": "DepthNet (cemslam train-depth)", "checkpoint": str(p.path),
                "checkpoint_step": p.step, "network_resolution": [p.width, p.height], "n_predicted": self.n,
                "mean_predict_ms": 1000 * self.total_s / max(self.n, 1)}


def prepared_stream(
    seq: TumSequence, odometry: FrontEnd, intrinsics: np.ndarray, prefetch: int,
    depth_fn: Callable[[np.ndarray], np.ndarray] | None = None, frame_ids: MutableSequence[int] | None = None,
) -> Iterator[tuple[PreparedFrame, np.ndarray | None]]:
    """Yield ``(prepared frame, flow from the previous frame or None)`` for every usable frame of ``seq``.

    Bad frames are skipped as `TumSequence.frames` decides (``dataset.skip_bad_frames``); the prepared
    frames are numbered 0, 1, 2, ... without gaps (what `Tracker` expects), and ``frame_ids`` (if given)
    receives the sequence position of each, in order.

    ``depth_fn`` maps a frame's (H, W, 3) uint8 RGB to (H, W) float32 metres; it supplies the depth of
    frames read without depth (``dataset.rgb_only``).

    With ``prefetch > 0`` a worker thread reads, prepares and computes the flow of up to ``prefetch``
    frames ahead (OpenCV releases the GIL, so this uses a second core while the main thread solves).
    Errors in the worker (e.g. an unreadable image) are re-raised here, in order.
    """
    flow = make_flow(odometry.config) if getattr(odometry, "uses_flow", True) else None

    def produce() -> Iterator[tuple[PreparedFrame, np.ndarray | None]]:
        prev: PreparedFrame | None = None
        for k, frame in enumerate(seq.frames()):
            cur = odometry.prepare(frame.rgb, _frame_depth(frame, depth_fn), intrinsics, k, frame.timestamp_s)
            if frame_ids is not None:
                frame_ids.append(frame.index)
            yield cur, (flow(prev, cur) if prev is not None and flow is not None else None)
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


def _static_depth(depth_m: np.ndarray, dynamic_mask: np.ndarray | None) -> np.ndarray:
    """``depth_m`` (h, w) metres with the pixels of ``dynamic_mask`` (h, w) bool (if any) set to 0 (invalid)."""
    return depth_m if dynamic_mask is None else np.where(dynamic_mask, np.float32(0.0), depth_m).astype(np.float32)


def _frontend_name(config: Config) -> str:
    fc = config.frontend
    if fc.flow_source == "open3d_legacy":
        return "open3d_legacy: Open3D compute_rgbd_odometry, RGBDOdometryJacobianFromHybridTerm"
    if fc.flow_source == "open3d_tensor":
        return "open3d_tensor: Open3D t.pipelines.odometry.rgbd_odometry_multi_scale, Method.Hybrid"
    flow = f"DIS {fc.flow.preset}" if fc.flow_source == "classical" else f"CeMNet Net_OF ({fc.checkpoint or 'bundled'})"
    if fc.flow_source == "cemnet2":
        flow = f"CeMNet^2 Net_OF + Net_SEG static layer ({fc.checkpoint or 'bundled'})"
    refine = " + photometric/depth refinement" if fc.photometric_iterations > 0 else ""
    return f"{fc.flow_source}: {flow} flow -> motion-field IRLS{refine}"


def _atomic_outputs(out_dir: Path) -> Path:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=".cemslam-partial-", dir=out_dir))
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write to the output folder ({e.strerror or e}); "
                          "choose another --out") from None


def _check_outputs_writable(out_dir: Path, map_path: Path | None) -> None:
    """Fail before tracking starts when ``out_dir`` (or the map's folder) cannot be written.

    Raises:
        OutputError: one line naming the folder.
    """
    os.rmdir(_atomic_outputs(out_dir))
    if map_path is not None:
        parent = map_path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"{map_path}: cannot create the map's folder ({e.strerror or e})") from None
        if map_path.is_dir() or not os.access(parent, os.W_OK):
            raise OutputError(f"{map_path}: cannot write the map there; choose another --map path")


PARTIAL_FILES = {
    "trajectory_raw.partial.tum": "chained front-end motions of the frames tracked before the run stopped",
    "trajectory_online.partial.tum": "the tracker's running estimate (keyframes, incremental pose graph) so far",
    "report.partial.json": "why and where the run stopped, gaps and skipped frames so far",
}
"""What a run that stops early (Ctrl-C, an error) leaves in ``out_dir``; a later complete run removes them."""


def _write_atomic(path: Path, write: Callable[[Path], None]) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)
    return path


def _gaps_report(tracker: Tracker, frame_ids: Sequence[int]) -> list[dict[str, Any]]:
    """Tracking gaps with sequence positions (``frame``) and timestamps, for the report."""
    ts = tracker.timestamps_s
    return [{"first_frame": frame_ids[g["first_frame"]], "last_frame": frame_ids[g["last_frame"]],
             "n_frames": g["last_frame"] - g["first_frame"] + 1, "start_s": ts[g["first_frame"]],
             "end_s": ts[g["last_frame"]], "reason": g["reason"], "bridge": tracker.config.tracking_loss.bridge}
            for g in tracker.gaps]


def _save_partial(out_dir: Path, seq: TumSequence, tracker: Tracker, frame_ids: Sequence[int],
                  error: BaseException) -> None:
    """Save the trajectory tracked so far under `PARTIAL_FILES` names; note where on ``error``.

    Sets ``error.partial_message`` (printed by the CLI) and adds it as a note (shown in tracebacks).
    Never raises: a failure here is logged and the original error goes on.
    """
    k = min(len(tracker.timestamps_s), len(tracker.T_world_raw), len(tracker.T_world_est), len(frame_ids))
    reason = "interrupted (Ctrl-C)" if isinstance(error, KeyboardInterrupt) else f"{type(error).__name__}: {error}"
    try:
        saved: list[Path] = []
        if k > 0:
            ts = np.asarray(tracker.timestamps_s[:k])
            head = f"cemslam PARTIAL run, stopped after {k} of {len(seq)} frames: {reason}"
            for name, poses in (("trajectory_raw.partial.tum", tracker.T_world_raw),
                                ("trajectory_online.partial.tum", tracker.T_world_est)):
                tr = Trajectory(ts, np.stack(poses[:k]))
                saved.append(_write_atomic(out_dir / name, lambda p, tr=tr: write_tum(p, tr, header=f"{head}\nT_world_cam")))
        info = {
            "cemslam_version": __version__, "sequence": str(seq.root), "reason": reason,
            "frames_tracked": k, "n_frames_in_sequence": len(seq),
            "last_frame": frame_ids[k - 1] if k else None,
            "last_timestamp_s": float(tracker.timestamps_s[k - 1]) if k else None,
            "tracking_gaps": _gaps_report(tracker, frame_ids), "skipped_frames": list(seq.skipped),
            "files": {name: PARTIAL_FILES[name] for name in PARTIAL_FILES if k or name.endswith(".json")},
        }
        saved.append(_write_atomic(out_dir / "report.partial.json", lambda p: write_json(p, info)))
    except Exception as e:  # noqa: BLE001 (never hide the error that stopped the run)
        log.error("could not save the partial trajectory in %s: %s", out_dir, e)
        return
    where = f"frame {frame_ids[k - 1]}" if k else "the start"
    msg = (f"stopped at {where} ({k} of {len(seq)} frames tracked); partial trajectory saved to {saved[0]}"
           if k else f"stopped before any frame was tracked; see {saved[0]}")
    error.partial_message = msg  # type: ignore[attr-defined]
    error.add_note(f"cemslam: {msg}")
    log.info("%s", msg)


def with_repeated_frames(tracked: Trajectory, repeated: list[dict[str, Any]]) -> Trajectory:
    """``tracked`` plus a pose for each repeated frame (`TumSequence.repeated`), in time order.

    A repeated frame keeps its own timestamp and gets the tracked trajectory's pose at its ``pose_at_s`` (the
    capture time of its depth image; `Trajectory.interpolate`): a frame whose depth is re-sent gets exactly
    the pose of the frame that first had that depth, one whose colour alone is re-sent the pose interpolated
    at its own time.
    """
    if not repeated:
        return tracked
    stamps = np.array([float(r["timestamp_s"]) for r in repeated])
    poses = tracked.interpolate(np.array([float(r["pose_at_s"]) for r in repeated]))
    return Trajectory(np.concatenate([tracked.timestamps_s, stamps]),
                      np.concatenate([tracked.T_world_cam, poses])).sorted_by_time()


def _repeated_report(repeated: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts and frame numbers of the repeated frames, for the report (not one record per frame)."""
    kinds = ("colour", "depth", "colour+depth")
    return {"n": len(repeated), **{k: sum(r["repeats"] == k for r in repeated) for k in kinds},
            "frames": [int(r["frame"]) for r in repeated]}


def _mean(values: list[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def write_fused_map(seq: TumSequence, optimized: Trajectory, config: Config, path: Path,
                    depth_fn: Callable[[np.ndarray], np.ndarray] | None = None,
                    frame_ids: Sequence[int] | None = None,
                    dynamic_mask: Callable[[int], np.ndarray | None] | None = None) -> Path:
    """Fuse every ``map.frame_stride``-th frame with its optimized pose into a mesh or point cloud (.ply).

    ``depth_fn`` (RGB (H, W, 3) uint8 -> (H, W) metres) gives the depth of frames read without depth.
    ``frame_ids``: sequence position of each pose of ``optimized`` (default: 0, 1, ...; differs when bad
    frames were skipped). ``dynamic_mask`` (pose index -> (h, w) bool at any resolution, or None) marks
    moving pixels that are left out (resized to the frame size, nearest).
    """
    import cv2

    from cemslam.backend.mapping import integrate_tsdf, point_cloud, write_map

    mc = config.map
    K = seq.intrinsics

    def frames() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for k in range(0, len(optimized), mc.frame_stride):
            f = seq.frame(frame_ids[k] if frame_ids is not None else k)
            depth = _frame_depth(f, depth_fn)
            m = dynamic_mask(k) if dynamic_mask is not None else None
            if m is not None:
                depth = _static_depth(depth, cv2.resize(m.astype(np.uint8), (depth.shape[1], depth.shape[0]),
                                                         interpolation=cv2.INTER_NEAREST) > 0)
            yield f.rgb, depth, optimized.T_world_cam[k]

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
    when everything has succeeded, so a failed run leaves no half-written outputs and an earlier run's
    files untouched. Whether ``out_dir`` (and the map's folder) can be written is checked before tracking.
    If tracking is interrupted (Ctrl-C) or fails, the poses so far are saved under the `PARTIAL_FILES`
    names and the exception is re-raised with a ``partial_message`` attribute saying where.

    Bad frames are skipped (``dataset.skip_bad_frames``; listed under ``skipped_frames``, no pose); lost
    tracking is bridged (`TrackingLossConfig`; listed under ``tracking_gaps``).

    Args:
        map_path: also write a fused map (``.ply``, see `MapConfig`) with the optimized poses.
        progress: optional callable that receives the number of frames (``total``) and returns an object
            with ``update(n)`` and ``close()`` (e.g. ``lambda total: tqdm(total=total)``).

    Raises:
        CemslamError: bad input (see `TumSequence`), an empty sequence, too many bad frames in a row,
            or an output folder that cannot be written (`OutputError`).
        KeyboardInterrupt: Ctrl-C (after saving the partial trajectory).
    """
    sequence_dir, out_dir = Path(sequence_dir), Path(out_dir)
    apply_runtime(config)
    seq = TumSequence(sequence_dir, config.dataset)
    K = seq.intrinsics.as_array()
    n = len(seq)
    if n < 2:
        raise CemslamError(f"{sequence_dir}: need at least 2 frames, found {n}")
    gt = read_tum(seq.groundtruth_path) if seq.groundtruth_path is not None else None
    _check_outputs_writable(out_dir, Path(map_path) if map_path is not None else None)
    frame_ids = array.array("q")  # sequence position of each tracked frame (bad frames are skipped)
    # RGB-only: the depth network's prediction replaces sensor depth everywhere (tracking, keyframes, depth
    # fusion, loop closure, map), since all of them take the depth of the prepared frames.
    depth_fn = TimedDepthPredictor(config) if config.dataset.rgb_only else None

    def load_frame(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = seq.frame(frame_ids[k])
        return f.rgb, _frame_depth(f, depth_fn), K

    # (sets up the keyframe model, importing Open3D: ~1 s)
    tracker = Tracker(config, frame_loader=load_frame, image_width=seq.intrinsics.width)
    log.info("running on %s: %d frames, intrinsics fx=%.2f fy=%.2f cx=%.2f cy=%.2f", sequence_dir, n, *K)
    bar = progress(n) if progress is not None else None
    t0 = time.perf_counter()
    frame_s = array.array("d")  # wall clock per frame, s: waiting for it (read, prepare, flow) + tracking it
    shown = 0  # frames of the sequence the progress bar has counted
    try:
        t_prev = t0
        for cur, flow in prepared_stream(seq, tracker.odometry, K, config.runtime.prefetch_frames, depth_fn,
                                         frame_ids):
            tracker.add_prepared(cur, flow)
            t_now = time.perf_counter()
            frame_s.append(t_now - t_prev)
            t_prev = t_now
            if bar is not None:  # by sequence position, so skipped (unreadable) frames advance it too
                pos = frame_ids[len(tracker.timestamps_s) - 1] + 1  # (the prefetch thread reads ahead)
                bar.update(pos - shown)
                shown = pos
        if bar is not None and shown < n:  # trailing skipped frames
            bar.update(n - shown)
        if len(tracker.timestamps_s) < 2:
            raise CemslamError(f"{sequence_dir}: need at least 2 readable frames, found {len(tracker.timestamps_s)}")
        t_front = time.perf_counter() - t0
        optimized_dict = tracker.finish()
    except BaseException as e:  # Ctrl-C or an error: keep what was tracked, then stop
        _save_partial(out_dir, seq, tracker, frame_ids, e)
        raise
    finally:
        if bar is not None:
            bar.close()
    t_total = time.perf_counter() - t0
    ts = np.array(tracker.timestamps_s)
    n_tracked = len(ts)
    optimized_tracked = Trajectory(ts, np.stack([optimized_dict[i] for i in range(n_tracked)]))
    del optimized_dict  # (one (4, 4) array per frame: ~3 MiB at 10,000 frames, freed before the evaluation)
    raw = with_repeated_frames(Trajectory(ts, tracker.T_world_raw.array()), seq.repeated)
    optimized = with_repeated_frames(optimized_tracked, seq.repeated)
    quality = tracker.edges.summary("odometry")
    frame_ms = 1000.0 * np.asarray(frame_s)
    marginals = []
    if config.output.keyframe_marginals and (config.backend.final_batch or not config.backend.incremental):
        try:
            for k in tracker.keyframe_indices:
                sig = np.sqrt(np.clip(np.diag(tracker.graph.marginal_covariance(k)), 0.0, None))
                marginals.append({"frame": k, "sigma_trans_m": sig[:3].tolist(),
                                  "sigma_rot_deg": np.degrees(sig[3:]).tolist()})
        except RuntimeError as e:  # GTSAM's Cholesky on weak bridges beside stiff edges (tracking gaps)
            log.warning("keyframe marginals not computed (%s)", str(e).strip().splitlines()[0])
            marginals = []
    stats = tracker.graph.last_stats
    tracker.release_graph()  # the evaluation and the outputs reuse its memory
    report: dict[str, Any] = {
        "cemslam_version": __version__,
        "sequence": str(sequence_dir),
        "n_frames": n_tracked,
        "n_frames_in_sequence": n,
        "n_poses_written": len(optimized),
        "keyframes": len(tracker.keyframe_indices),
        "timing": {
            "total_s": t_total,
            "frontend_s": t_front,
            "backend_s": t_total - t_front,
            "fps": n_tracked / t_total,
            "frame_ms": {"p50": float(np.percentile(frame_ms, 50)), "p90": float(np.percentile(frame_ms, 90)),
                         "p99": float(np.percentile(frame_ms, 99)), "max": float(frame_ms.max())},
            "note": "wall clock of the whole run (reading, front end, pose graph), excluding evaluation and writing; "
                    "frame_ms: per-frame wall clock while streaming (waiting for the frame + tracking it)",
        },
        "frontend": {
            "name": _frontend_name(config) + (
                f"; depth predicted from RGB by DepthNet ({depth_fn.predictor.path})" if depth_fn else ""),
            "failures": tracker.failures,
            **quality,
            "keyframe_edges": tracker.edges.count("keyframe"),
        },
        "backend": {k: v for k, v in stats.items()},
        "model": tracker.model_report(),
        "depth": depth_fn.report() if depth_fn else {"source": "sensor"},
        "tracking_gaps": _gaps_report(tracker, frame_ids),
        "skipped_frames": list(seq.skipped),
        "repeated_frames": _repeated_report(seq.repeated),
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
            try:
                report["metrics"] = {
                    "raw": evaluate(raw, gt, align=ec.align, max_diff_s=ec.max_diff_s),
                    "optimized": evaluate(optimized, gt, align=ec.align, max_diff_s=ec.max_diff_s),
                }
                T_align = ate(optimized, gt, align=ec.align, max_diff_s=ec.max_diff_s).T_gt_est_alignment
            except TrajectoryError as e:  # e.g. a run lost from start to end: keep the outputs, say why
                log.warning("no accuracy metrics: %s", e)
                report["metrics"], report["metrics_error"] = None, str(e)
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
        for name in PARTIAL_FILES:  # left by an earlier run that stopped early
            (out_dir / name).unlink(missing_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write the outputs ({e.strerror or e})") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    if map_path is not None:
        files.append(write_fused_map(seq, optimized_tracked, config, Path(map_path), depth_fn, frame_ids,
                                     tracker.dynamic_mask))
        log.info("map written to %s", map_path)
    return RunResult(out_dir, raw, optimized, report, files)
