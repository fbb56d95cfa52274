"""The tracker: streams prepared frames through the front end and builds the pose graph.

Per frame: a frame-to-frame edge (or a bridging factor when the pair is lost, `cemslam.slam.tracking_loss`),
a keyframe-to-frame edge (`cemslam.slam.keyframes`) and, on keyframes, the keyframe model's factor
(`cemslam.slam.model_factors`), the incremental solution and the loop search (`cemslam.slam.loop_search`).
"""

from __future__ import annotations

import array
import logging
from typing import Any

import numpy as np

from cemslam.backend.compact import PoseMap
from cemslam.backend.loop_closure import LoopClosure, LoopClosureDetector
from cemslam.backend.pose_graph import PoseGraph
from cemslam.config import Config
from cemslam.frontend.odometry import Odometry, PreparedFrame, working_factor
from cemslam.geometry.trajectory import PoseBuffer
from cemslam.memory import release_free_memory
from cemslam.slam.consistency import ChainGate
from cemslam.slam.edges import Edge, EdgeLog, fail_if_not_finite, is_finite
from cemslam.slam.frontends import make_odometry
from cemslam.slam.keyframes import needs_new_keyframe, static_keyframe, track_from_keyframe
from cemslam.slam.loop_search import LoopSearch
from cemslam.slam.loop_verify import FrameLoader
from cemslam.slam.model_factors import ModelFactors
from cemslam.slam.observer import RunObserver
from cemslam.slam.tracking_loss import TrackingLoss

log = logging.getLogger(__name__)


class Tracker:
    """Streams frames through the front end and builds the pose graph (raw chain + keyframe edges).

    Holds only the previous frame and the current keyframe in memory; per frame it keeps its timestamp and
    poses, the pose graph its measurements (compactly, see `PoseGraphConfig.marginalize_frames`), the loop
    detector features of its keyframes (images of the recent ones only, given a ``frame_loader``).
    """

    EDGE_WINDOW = 1000
    """Front-end edges kept in full (`EdgeLog`); the report's statistics cover all of them."""

    def __init__(self, config: Config, frame_loader: FrameLoader | None = None, image_width: int | None = None,
                 observer: RunObserver | None = None) -> None:
        """Args: config; frame_loader (re-reads frame k for loop verification); image_width: the sequence's
        image width in pixels, if known (the keyframe model is then not even set up when its working width is
        below ``model.min_width``, saving Open3D's import); observer: told of keyframes and loop closures."""
        self.config = config
        self.observer = observer
        self.odometry = make_odometry(config)
        self.graph = PoseGraph(config.backend)
        self.timestamps_s = array.array("d")  # per frame, seconds (8 bytes each, not a float object)
        self.T_world_cam_raw = PoseBuffer(spill=True)  # per frame: chained front-end motions
        self.T_world_cam_est = PoseBuffer(spill=True)  # per frame: the online estimate (keyframe pose x tracking)
        self.edges = EdgeLog(self.EDGE_WINDOW)
        self.keyframe_indices: list[int] = []
        self.tracking_loss = TrackingLoss(config.tracking_loss)
        self.gate = ChainGate(config.gating)
        """The raw chain's covariance; keyframe, model and loop factors are tested against it."""
        self.loop_search = LoopSearch(config, self.odometry, frame_loader, self.gate, observer)
        working_width = (None if image_width is None
                         else image_width // working_factor(image_width, config.frontend.max_width))
        self.model_factors = ModelFactors(config.model, self.graph, working_width, self.gate,
                                          worker_process=config.runtime.model_process,
                                          worker_threads=config.runtime.model_threads)
        self.dynamic_masks: dict[int, tuple[tuple[int, int], np.ndarray]] = {}
        """Per frame index, the front end's mask of moving pixels (``cemnet2``) as ``(shape, packed bits)``, kept for
        every ``map.frame_stride``-th frame (the ones the map fuses); see `dynamic_mask`. A keyframe's static depth
        uses the mask carried by the frame itself."""
        self._released = False  # `release_tracking_state` was called
        self._prev: PreparedFrame | None = None
        self._kf: PreparedFrame | None = None
        self._T_kf_prev = np.eye(4)
        self._T_ref_cur_last = np.eye(4)  # the last good frame-to-frame motion (the next pair's initial guess)

    # -- what the report and the tests read ------------------------------------------------------------------

    @property
    def failures(self) -> int:
        """Lost frames (bridged)."""
        return self.tracking_loss.failures

    @property
    def gaps(self) -> list[dict[str, Any]]:
        """Tracking gaps: ``{"first_frame", "last_frame", "reason"}`` (frame indices of this tracker)."""
        return self.tracking_loss.gaps

    @property
    def loop_detector(self) -> LoopClosureDetector | None:
        """The loop detector (None when disabled or after `release_tracking_state`)."""
        return self.loop_search.detector

    @property
    def loops(self) -> list[LoopClosure]:
        """The loop closures added to the graph."""
        return self.loop_search.loops

    def model_report(self) -> dict[str, Any]:
        """What the keyframe model did (for ``report.json``): alignments, rejections, size."""
        return self.model_factors.report()

    def dynamic_mask(self, i: int) -> np.ndarray | None:
        """(h, w) bool mask of frame ``i``'s moving pixels at working resolution, or None (none segmented)."""
        item = self.dynamic_masks.get(i)
        if item is None:
            return None
        shape, bits = item
        return np.unpackbits(bits, count=shape[0] * shape[1]).reshape(shape).astype(bool)

    # -- tracking ---------------------------------------------------------------------------------------------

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
            self._start(cur)
            return
        odo, lost = self._track_pair(cur, flow_from_prev)
        if lost is not None:
            self._bridge(cur, lost)
            return
        if self.tracking_loss.lost:
            self._reanchor(i)
        self.edges.append(Edge(i - 1, i, odo, "odometry"))
        self.gate.advance(odo.T_ref_cur, odo.cov_v_omega)
        if odo.dynamic_mask is not None:
            cur.dynamic_mask = odo.dynamic_mask
            cur.mover_pull = odo.mover_pull
            if i % self.config.map.frame_stride == 0:  # only the frames the map fuses need it later
                self.dynamic_masks[i] = (odo.dynamic_mask.shape, np.packbits(odo.dynamic_mask))
        self.T_world_cam_raw.append(self.T_world_cam_raw[-1] @ odo.T_ref_cur)
        kf = self._kf if self._kf is not None else self._prev
        kf_idx = kf.index
        T_kf_cur, kf_inliers = self._keyframe_edge(kf, cur, self._T_kf_prev @ odo.T_ref_cur, odo.quality.inlier_ratio)
        T_world_cam_cur = self.T_world_cam_est[kf_idx] @ T_kf_cur
        self.T_world_cam_est.append(T_world_cam_cur)
        self.graph.add_pose(i, T_world_cam_cur)
        for e in self.edges[-2:]:
            if e.j == i:
                self.graph.add_between(e.i, e.j, e.odometry.T_ref_cur, e.graph_covariance(), kind=e.kind)
        self._T_ref_cur_last = odo.T_ref_cur
        if needs_new_keyframe(self.config.keyframes, T_kf_cur, i - kf_idx, kf_inliers):
            cur = self._new_keyframe(cur)
        else:
            self._T_kf_prev = T_kf_cur
            if self.config.model.every_frame:
                self.model_factors.align_frame(cur, kf_idx, self.T_world_cam_est)
        self._prev = cur

    def start_workers(self) -> None:
        """Start the keyframe model's worker process now (``runtime.model_process``, if the run uses the model), so
        that its imports overlap what comes before the first frame; the first frame starts it otherwise."""
        self.model_factors.start()

    def _start(self, cur: PreparedFrame) -> None:
        """The first frame: the origin (prior) and the first keyframe."""
        self.T_world_cam_raw.append(np.eye(4))
        self.T_world_cam_est.append(np.eye(4))
        self.graph.add_pose(0, np.eye(4))
        self.graph.add_prior(0, np.eye(4))
        self._prev = self._kf = cur
        self.keyframe_indices.append(0)
        self.loop_search.store(cur, np.eye(4))
        self.model_factors.start()  # (a worker process, if any, starts importing while the first frames are tracked)
        if self.observer is not None:
            self.observer.on_keyframe(0, np.eye(4))

    def _track_pair(self, cur: PreparedFrame, flow_from_prev: Any) -> tuple[Odometry | None, str | None]:
        """The frame-to-frame estimate from the previous frame, and why the pair is lost (None when tracked)."""
        prev = self._prev
        lost = self.tracking_loss.untrackable(prev, cur)
        if lost is not None:
            return None, lost
        try:
            if flow_from_prev is None:
                odo = self.odometry.track(prev, cur, self._T_ref_cur_last)
            else:
                flow, dyn = flow_from_prev if isinstance(flow_from_prev, tuple) else (flow_from_prev, None)
                odo = self.odometry.track_with_flow(prev, cur, flow, self._T_ref_cur_last, dynamic_mask=dyn)
        except np.linalg.LinAlgError as e:  # a singular system in the front end is a failed pair too
            return None, f"front end: {e}"
        fail_if_not_finite(odo)
        if odo.quality.ok and (why := self.tracking_loss.implausible(prev, cur, odo.T_ref_cur)) is not None:
            odo.quality.ok, odo.quality.reason = False, why
        return odo, None if odo.quality.ok else odo.quality.reason

    def _keyframe_edge(self, kf: PreparedFrame, cur: PreparedFrame, T_kf_cur: np.ndarray, inlier_ratio: float
                       ) -> tuple[np.ndarray, float]:
        """Track ``cur`` from keyframe ``kf`` too (unless ``kf`` is the previous frame); log a good edge.

        Returns the (4, 4) ``T_kf_cur`` (the keyframe edge's, else the chained guess) and the inlier ratio that
        decides about a new keyframe (the keyframe edge's, else ``inlier_ratio`` of the frame-to-frame edge).
        """
        kcfg = self.config.keyframes
        if not kcfg.enabled or kf.index == cur.index - 1:
            return T_kf_cur, inlier_ratio
        kodo = track_from_keyframe(self.odometry, kcfg, kf, cur, T_kf_cur)
        cov = None
        if kodo.quality.ok and is_finite(kodo):
            # (calibrated: the edge shares most of its error with the frame edges it spans, see ChainGate.scale)
            cov = self.gate.admit("keyframe", kf.index, cur.index, kodo.T_ref_cur, kodo.cov_v_omega)
            if cov is None:
                kodo.quality.ok, kodo.quality.reason = False, "disagrees with the front-end chain"
        if kodo.quality.ok and is_finite(kodo):
            self.edges.append(Edge(kf.index, cur.index, kodo, "keyframe", cov))
            T_kf_cur = kodo.T_ref_cur
        else:
            log.info("frame %d: keyframe tracking from %d failed (%s)", cur.index, kf.index, kodo.quality.reason)
        return T_kf_cur, kodo.quality.inlier_ratio

    def _bridge(self, cur: PreparedFrame, reason: str) -> None:
        """Give the lost frame ``cur`` a pose from a weak factor (see `TrackingLossConfig`); open or extend a gap."""
        i = cur.index
        odo = self.tracking_loss.bridge(cur, reason, self._T_ref_cur_last)
        T_prev_cur = odo.T_ref_cur
        self.edges.append(Edge(i - 1, i, odo, "bridge"))
        self.T_world_cam_raw.append(self.T_world_cam_raw[-1] @ T_prev_cur)
        T_world_cam_cur = self.T_world_cam_est[-1] @ T_prev_cur
        self.T_world_cam_est.append(T_world_cam_cur)
        self.graph.add_pose(i, T_world_cam_cur)
        self.graph.add_between(i - 1, i, T_prev_cur, odo.cov_v_omega, kind="bridge")
        self.gate.advance(T_prev_cur, odo.cov_v_omega)
        self._kf = None  # nothing is tracked from a keyframe before the gap
        self._prev = cur

    def _reanchor(self, i: int) -> None:
        """First good pair ``(i - 1, i)`` after a gap: frame ``i - 1`` becomes a keyframe (the new anchor)."""
        self.tracking_loss.recover(i)
        if self._prev is not None:
            self._prev = self._new_keyframe(self._prev, gap_start=self.tracking_loss.gaps[-1]["first_frame"])

    def _new_keyframe(self, cur: PreparedFrame, gap_start: int | None = None) -> PreparedFrame:
        """Make ``cur`` the keyframe (its moving pixels removed from its depth); update the incremental solution.
        ``gap_start``: ``cur`` is the first keyframe after a tracking gap that started at this frame (the loop
        search looks for the place before the gap).

        Returns the keyframe as it will be tracked from (with static depth).
        """
        i = cur.index
        self.gate.keep(i)
        cur = static_keyframe(cur, self.odometry)
        self._kf = cur
        self._T_kf_prev = np.eye(4)
        self.keyframe_indices.append(i)
        self.graph.add_keyframe(i)  # the frames since the previous keyframe become one factor (bounded memory)
        incremental = self.config.backend.incremental
        if self.config.runtime.loop_search_thread:
            # Earlier keyframes' searches ran while this keyframe's frames were tracked: the one due here first
            # (``runtime.loop_search_lag`` keyframes back; the later ones go on in the background).
            self.loop_search.join(self.T_world_cam_est, self.graph, keep=self.config.runtime.loop_search_lag - 1)
            self.model_factors.align_keyframe(cur, self.T_world_cam_est)
            if incremental:
                self._update_incremental(i)
            self.loop_search.submit(cur, self.T_world_cam_est, self.graph, gap_start)
        else:
            self.model_factors.align_keyframe(cur, self.T_world_cam_est)
            if incremental:
                self._update_incremental(i)
            if self.loop_search.add_keyframe(cur, self.T_world_cam_est, self.graph, gap_start) and incremental:
                self._update_incremental(i)
        if self.observer is not None:
            self.observer.on_keyframe(i, self.T_world_cam_est[i])
        return cur

    def _update_incremental(self, i: int) -> None:
        """One ISAM2 update; frame ``i``'s online estimate becomes its incremental pose."""
        self.graph.update_incremental()
        self.T_world_cam_est[i] = self.graph.incremental_pose(i)

    # -- the end ------------------------------------------------------------------------------------------------

    def finish(self) -> PoseMap:
        """Final optimisation: batch LM over the full graph, or the ISAM2 estimate. Call once, after the last frame.

        What only tracking needs is freed first (`release_tracking_state`; with the batch, ISAM2 too) and the
        heap's free pages are given back (`release_free_memory`), so the final optimisation and the evaluation reuse
        that memory instead of adding to the run's peak.

        Returns:
            (4, 4) ``T_world_cam`` per tracker frame index (`PoseMap.dense` gives them as one array).
        """
        self.loop_search.join(self.T_world_cam_est, self.graph)  # (the last keyframes' searches, if in the background)
        self.model_factors.join()  # (the last keyframe's model alignment, if in the worker process)
        self.release_tracking_state()
        if self.config.backend.final_batch or not self.config.backend.incremental:
            self.graph.release_incremental()
            release_free_memory()
            return self.graph.optimize()
        self.graph.update_incremental()
        estimate = self.graph.incremental_estimate()
        self.graph.release_incremental()
        release_free_memory()
        return estimate

    def release_graph(self) -> None:
        """Free the pose graph (its `PoseGraph.last_stats` stay) and the online per-frame estimates, once the
        final optimum, its statistics and the marginals have been read (after `finish`)."""
        self.graph.release()
        self.T_world_cam_est = PoseBuffer()

    def release_tracking_state(self) -> None:
        """Free what only tracking more frames needs: the loop detector's keyframe database, the previous frame
        and keyframe, the recent edges (their statistics stay) and the keyframe model (its report is kept for
        `model_report`). Poses, timestamps, the pose graph, the loop
        closures found, the tracking gaps and the dynamic masks stay. No frame may be added afterwards.
        """
        self.model_factors.release()
        self.loop_search.release()
        self._prev = self._kf = None
        self.edges.drop_recent()
        self._released = True
