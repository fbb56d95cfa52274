"""Loop search on keyframes: store each in the loop detector, look for closures, verify them, add loop factors."""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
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

log = logging.getLogger(__name__)


class LoopSearch:
    """The loop detector's keyframe database and the closures found (`LoopClosureConfig`, `LoopRefinementConfig`).

    Without a ``frame_loader`` the detector keeps every keyframe image (dense verification needs them).

    With ``runtime.loop_search_thread`` the searches run one after another in a background thread, in the order
    submitted; the tracker joins each ``runtime.loop_search_lag`` keyframes after its own. The detector is only
    touched by that thread once a search is pending, so what `submit` needs of it comes from the joined searches.
    Which keyframes search is decided in that order too, so it is the same at any lag; what the lag changes is the
    pose estimates a search is given (closures joined later reach the incremental solution later).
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
        self._n_submitted = 0  # keyframes submitted (a search's ordinal)
        # Submitted searches not joined yet, oldest first: (keyframe index, result). The result is the verified
        # closures and the detector's stored keyframe indices after the search.
        self._pending: deque[tuple[int, Future[tuple[list[LoopClosure], tuple[int, ...]]]]] = deque()
        self._stored: tuple[int, ...] = ()  # the detector's keyframes after the last joined search
        # Whether a keyframe searches is decided in the searches' own order (`_search`), from the searches before
        # it: the same decisions at any lag, in the background or not. Only `_search` touches these.
        self._last_closure = -(1 << 30)  # ordinal of the last search that found closures
        self._last_searched = -(1 << 30)  # frame index of the last keyframe searched (not a relocalization)
        self._relocalize: tuple[int, int] | None = None  # (gap start frame, relocalization searches left)
        self._executor = (ThreadPoolExecutor(1, thread_name_prefix="loop-search")
                          if self.detector is not None and config.runtime.loop_search_thread else None)

    def store(self, kf: PreparedFrame, T_world_cam: np.ndarray) -> None:
        """Store keyframe ``kf`` (pose ``T_world_cam`` (4, 4)) without searching (the first keyframe)."""
        if self.detector is not None:
            if self._pending:
                raise RuntimeError("LoopSearch.store: a search is pending")
            self.detector.add_keyframe(kf.index, kf.gray, kf.depth_m, kf.intrinsics, T_world_cam)
            self._stored = tuple(self.detector.keyframes)

    def add_keyframe(self, kf: PreparedFrame, T_world_cam_est: Sequence[np.ndarray], graph: PoseGraph,
                     gap_start: int | None = None) -> bool:
        """Store keyframe ``kf``, search the earlier keyframes for closures, add the verified ones to ``graph``.

        ``T_world_cam_est``: (4, 4) online estimate per tracker frame (the detector's gate uses the ISAM2
        estimates instead under ``backend.incremental``). No search right after a closure
        (``loops.min_keyframes_between_closures``).

        Closures that disagree with the front-end chain (``gate``) are dropped.

        Returns:
            Whether a loop factor was added.
        """
        self.submit(kf, T_world_cam_est, graph, gap_start)
        return self.join(T_world_cam_est, graph)

    @property
    def pending(self) -> int:
        """Searches submitted and not joined yet."""
        return len(self._pending)

    def submit(self, kf: PreparedFrame, T_world_cam_est: Sequence[np.ndarray], graph: PoseGraph,
               gap_start: int | None = None) -> None:
        """Start `add_keyframe`'s work for ``kf``: in the background thread (``runtime.loop_search_thread``) or now.

        Its closures enter ``graph`` at the `join` that takes it (searches are joined in the order submitted).
        Whether ``kf`` searches at all is decided when its turn comes, from the searches before it, so the
        decisions are those of the synchronous order at any lag:

        - none for a keyframe within ``loops.min_keyframes_between_closures`` of one whose search found closures
          (verified; with ``gating.kinds`` testing loops, also when the gate then rejects them);
        - none for a keyframe fewer than ``loops.min_frames_between_searches`` frames after the last one that
          searched (by frame index).

        ``gap_start``: ``kf`` is the first keyframe after a tracking gap that started at this frame. It and the next
        keyframes, up to ``loops.relocalize_keyframes`` in all or until one of them closes a loop, are searched in
        any case, against the keyframes before the gap (`LoopClosureDetector.detect`): the estimate across a gap
        is a guess, and this is how the run finds its way back to the map it had.
        """
        if self.detector is None:
            return
        lag = self.config.runtime.loop_search_lag if self._executor is not None else 1
        if len(self._pending) >= lag:
            raise RuntimeError(f"LoopSearch.submit: {len(self._pending)} searches pending, at most {lag - 1} may be")
        i = kf.index
        n = self._n_submitted
        self._n_submitted += 1
        # The gate's estimates: one ISAM2 calculateEstimate for the stored keyframes (not one query each). The
        # detector's keyframes after the last joined search, the pending ones and this one: a superset of what it
        # will hold when this search runs (it forgets keyframes, never gains others).
        stored = sorted({*self._stored, *(p[0] for p in self._pending), i})
        estimates = (graph.incremental_poses(stored) if self.config.backend.incremental
                     else {k: T_world_cam_est[k] for k in stored})
        work = (n, kf, np.array(T_world_cam_est[i]), estimates, gap_start)
        if self._executor is not None:
            future = self._executor.submit(self._search, *work)
        else:
            future = Future()
            future.set_result(self._search(*work))  # (an error leaves nothing pending)
        self._pending.append((i, future))

    def _search(self, n: int, kf: PreparedFrame, T_world_cam: np.ndarray, estimates: dict[int, np.ndarray],
                gap_start: int | None) -> tuple[list[LoopClosure], tuple[int, ...]]:
        """Store keyframe ``kf`` (search ``n``) in the detector; decide whether it searches (see `submit`); if so,
        detect and verify its closures (not yet gated).

        Returns the closures and the detector's stored keyframe indices afterwards.
        """
        assert self.detector is not None
        loops = self.config.loops
        record = self.detector.add_keyframe(kf.index, kf.gray, kf.depth_m, kf.intrinsics, T_world_cam)
        if gap_start is not None:
            self._relocalize = (gap_start, loops.relocalize_keyframes)
        before = None  # relocalizing: search the keyframes before this frame
        if self._relocalize is not None and self._relocalize[1] > 0:
            before = self._relocalize[0]
            self._relocalize = (before, self._relocalize[1] - 1)
        if before is None:
            why = None
            if n - self._last_closure <= loops.min_keyframes_between_closures:
                why = f"within {loops.min_keyframes_between_closures} keyframes of the last closure"
            elif kf.index - self._last_searched < loops.min_frames_between_searches:
                why = f"fewer than {loops.min_frames_between_searches} frames after the last search"
            if why is not None:
                log.debug("keyframe %d stored, not searched: %s", kf.index, why)
                return [], tuple(self.detector.keyframes)
            self._last_searched = kf.index
        found = [c for c in (self.verifier.verify(c, kf, self.detector)
                             for c in self.detector.detect(record, estimates, before)) if c is not None]
        if found:
            self._last_closure = n
            if before is not None:  # back on the map: the next keyframes search as usual
                self._relocalize = None
        return found, tuple(self.detector.keyframes)

    def join(self, T_world_cam_est: Sequence[np.ndarray], graph: PoseGraph, keep: int = 0) -> bool:
        """Wait for the oldest submitted searches until at most ``keep`` are pending; add their closures that the
        gate admits to ``graph``.

        Returns:
            Whether a loop factor was added.
        """
        added = False
        while len(self._pending) > keep:
            _, future = self._pending.popleft()
            found, self._stored = future.result()
            closures = [c for c in (self._admitted(c) for c in found) if c is not None]
            for c in closures:
                graph.add_between(c.i, c.j, c.T_i_j, c.cov_v_omega, kind="loop",
                                  robust=self.config.loop_refinement.robust)
                self.loops.append(c)
                if self.observer is not None:
                    self.observer.on_loop(c, T_world_cam_est[c.i], T_world_cam_est[c.j])
            added = added or bool(closures)
        return added

    def _admitted(self, closure: LoopClosure | None) -> LoopClosure | None:
        """``closure`` with the covariance the ``gate`` gives it, or None (none, or the gate rejects it)."""
        if closure is None or self.gate is None:
            return closure
        cov = self.gate.admit("loop", closure.i, closure.j, closure.T_i_j, closure.cov_v_omega)
        return None if cov is None else dataclasses.replace(closure, cov_v_omega=cov)

    def release(self) -> None:
        """Free the keyframe database and the verification flow; `loops` stay. No keyframe may be added after.
        A search still pending is waited for and dropped (`join` it first to keep its closures)."""
        for _, future in self._pending:
            future.result()
        self._pending.clear()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        self.detector = None
        self.verifier.release()
