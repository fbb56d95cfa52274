"""Loop search on keyframes: store each in the loop detector, look for closures, verify them, add loop factors."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from cemslam.backend.loop_closure import LoopClosure, LoopClosureDetector
from cemslam.backend.pose_graph import PoseGraph
from cemslam.config import Config
from cemslam.frontend.odometry import PreparedFrame
from cemslam.slam.consistency import ChainGate
from cemslam.slam.frontends import FrontEnd
from cemslam.slam.loop_verify import FrameLoader, LoopVerifier
from cemslam.slam.observer import RunObserver


class LoopSearch:
    """The loop detector's keyframe database and the closures found (`LoopClosureConfig`, `LoopRefinementConfig`).

    Without a ``frame_loader`` the detector keeps every keyframe image (dense verification needs them).
    """

    def __init__(self, config: Config, odometry: FrontEnd, frame_loader: FrameLoader | None = None,
                 gate: ChainGate | None = None, observer: RunObserver | None = None) -> None:
        self.config = config
        self.observer = observer
        """Told of each closure added (None: nobody)."""
        self.gate = gate
        """Tests each verified closure against the front-end chain before it enters the graph (None: no test)."""
        loops_cfg = config.loops if frame_loader is not None else dataclasses.replace(config.loops, keep_images=0)
        self.detector = LoopClosureDetector(loops_cfg) if config.loops.enabled else None
        self.verifier = LoopVerifier(config.loop_refinement, odometry, frame_loader)
        self.loops: list[LoopClosure] = []
        """Every closure added to the graph, in order."""
        self._kf_since_closure = 1 << 30  # keyframes since the last one that closed a loop
        self._pending: Future[list[LoopClosure]] | None = None  # the submitted search (done at once without a thread)
        self._executor = (ThreadPoolExecutor(1, thread_name_prefix="loop-search")
                          if self.detector is not None and config.runtime.loop_search_thread else None)

    def store(self, kf: PreparedFrame, T_world_cam: np.ndarray) -> None:
        """Store keyframe ``kf`` (pose ``T_world_cam`` (4, 4)) without searching (the first keyframe)."""
        if self.detector is not None:
            self.detector.add_keyframe(kf.index, kf.gray, kf.depth_m, kf.intrinsics, T_world_cam)

    def add_keyframe(self, kf: PreparedFrame, T_world_cam_est: Sequence[np.ndarray], graph: PoseGraph) -> bool:
        """Store keyframe ``kf``, search the earlier keyframes for closures, add the verified ones to ``graph``.

        ``T_world_cam_est``: (4, 4) online estimate per tracker frame (the detector's gate uses the ISAM2
        estimates instead under ``backend.incremental``). No search right after a closure
        (``loops.min_keyframes_between_closures``).

        Closures that disagree with the front-end chain (``gate``) are dropped.

        Returns:
            Whether a loop factor was added.
        """
        self.submit(kf, T_world_cam_est, graph)
        return self.join(T_world_cam_est, graph)

    def submit(self, kf: PreparedFrame, T_world_cam_est: Sequence[np.ndarray], graph: PoseGraph) -> None:
        """Start `add_keyframe`'s work for ``kf``: in the background thread (``runtime.loop_search_thread``) or now.
        Its closures enter ``graph`` at the next `join`, which must come before the next `submit`."""
        if self.detector is None:
            return
        if self._pending is not None:
            raise RuntimeError("LoopSearch.submit: the previous search was not joined")
        i = kf.index
        self._kf_since_closure += 1
        search = self._kf_since_closure > self.config.loops.min_keyframes_between_closures
        estimates: dict[int, np.ndarray] = {}
        if search:  # the gate's estimates: one ISAM2 calculateEstimate for the stored keyframes (not one query each)
            stored = [*self.detector.keyframes, i]
            estimates = (graph.incremental_poses(stored) if self.config.backend.incremental
                         else {k: T_world_cam_est[k] for k in stored})
        T_world_cam = np.array(T_world_cam_est[i])
        work = (kf, T_world_cam, search, estimates)
        if self._executor is not None:
            self._pending = self._executor.submit(self._search, *work)
        else:
            found = self._search(*work)  # (an error leaves nothing pending)
            self._pending = Future()
            self._pending.set_result(found)

    def _search(self, kf: PreparedFrame, T_world_cam: np.ndarray, search: bool, estimates: dict[int, np.ndarray]
                ) -> list[LoopClosure]:
        """Store ``kf`` in the detector; when ``search``, detect and verify its closures (not yet gated)."""
        assert self.detector is not None
        record = self.detector.add_keyframe(kf.index, kf.gray, kf.depth_m, kf.intrinsics, T_world_cam)
        if not search:
            return []
        found = [self.verifier.verify(c, kf, self.detector) for c in self.detector.detect(record, estimates)]
        return [c for c in found if c is not None]

    def join(self, T_world_cam_est: Sequence[np.ndarray], graph: PoseGraph) -> bool:
        """Wait for the submitted search (if any); add its closures that the gate admits to ``graph``.

        Returns:
            Whether a loop factor was added.
        """
        pending, self._pending = self._pending, None
        if pending is None:
            return False
        found = pending.result()
        closures = [c for c in (self._admitted(c) for c in found) if c is not None]
        if closures:
            self._kf_since_closure = 0
        for c in closures:
            graph.add_between(c.i, c.j, c.T_i_j, c.cov_v_omega, kind="loop", robust=self.config.loop_refinement.robust)
            self.loops.append(c)
            if self.observer is not None:
                self.observer.on_loop(c, T_world_cam_est[c.i], T_world_cam_est[c.j])
        return bool(closures)

    def _admitted(self, closure: LoopClosure | None) -> LoopClosure | None:
        """``closure`` with the covariance the ``gate`` gives it, or None (none, or the gate rejects it)."""
        if closure is None or self.gate is None:
            return closure
        cov = self.gate.admit("loop", closure.i, closure.j, closure.T_i_j, closure.cov_v_omega)
        return None if cov is None else dataclasses.replace(closure, cov_v_omega=cov)

    def release(self) -> None:
        """Free the keyframe database and the verification flow; `loops` stay. No keyframe may be added after.
        A search still pending is waited for and dropped (`join` it first to keep its closures)."""
        if self._pending is not None:
            self._pending.result()
        self._pending = None
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        self.detector = None
        self.verifier.release()
