"""Loop search in the background: searches joined in order, ``runtime.loop_search_lag`` keyframes after their own.

A fake detector answers each keyframe with the closures given for it (and can hold a search until released), so the
tests see exactly when a search runs, what it was given and when its closures reach the graph.
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from cemslam.backend.loop_closure import LoopClosure
from cemslam.config import load_config
from cemslam.slam.loop_search import LoopSearch


class _Detector:
    """Stores keyframe indices; ``detect`` returns ``closures[j]`` (older keyframe indices) for keyframe ``j``."""

    def __init__(self, closures: dict[int, list[int]], hold: dict[int, threading.Event] | None = None) -> None:
        self.closures, self.hold = closures, hold or {}
        self.keyframes: dict[int, int] = {}
        self.estimates_seen: dict[int, list[int]] = {}  # keyframe -> the estimate keys its search was given
        self.searched: list[int] = []
        self.relocalized: dict[int, int] = {}  # keyframe -> the gap start its search was told to look before

    def add_keyframe(self, index, gray, depth_m, intrinsics, T_world_kf):  # noqa: ANN001, ANN201
        if index in self.hold:
            assert self.hold[index].wait(10.0)
        self.keyframes[index] = index
        return index

    def detect(self, record, estimates, relocalize_before=None):  # noqa: ANN001, ANN201
        self.searched.append(record)
        if relocalize_before is not None:
            self.relocalized[record] = relocalize_before
        self.estimates_seen[record] = sorted(estimates)
        return [LoopClosure(i, record, np.eye(4), np.eye(6), 50, 0.8, 1.0, 0.3) for i in self.closures.get(record, [])]


class _Graph:
    """Records loop factors; every pose's online estimate is the identity."""

    def __init__(self) -> None:
        self.loops: list[tuple[int, int]] = []

    def add_between(self, i, j, T_i_j, cov, kind, robust=None):  # noqa: ANN001, ANN201
        self.loops.append((i, j))

    def incremental_poses(self, idx):  # noqa: ANN001, ANN201
        return {k: np.eye(4) for k in idx}


def _search(threaded: bool, lag: int, detector: _Detector, min_between: int = 3) -> LoopSearch:
    cfg = load_config(None, [f"runtime.loop_search_thread={str(threaded).lower()}", f"runtime.loop_search_lag={lag}",
                             f"loops.min_keyframes_between_closures={min_between}"])
    search = LoopSearch(cfg, odometry=None)  # type: ignore[arg-type]
    search.detector = detector  # type: ignore[assignment]
    search.verifier = SimpleNamespace(verify=lambda c, kf, det: c, release=lambda: None)  # type: ignore[assignment]
    return search


def _kf(i: int) -> SimpleNamespace:
    return SimpleNamespace(index=i, gray=None, depth_m=None, intrinsics=None)


def _run(search: LoopSearch, keyframes: list[int], lag: int, graph: _Graph, gaps: dict[int, int] | None = None
         ) -> None:
    """What the tracker does: store the first keyframe; at each later one join down to ``lag - 1`` pending, then
    submit (``gaps``: keyframe -> start of the tracking gap it ends); at the end join the rest."""
    T = [np.eye(4)] * (max(keyframes) + 1)
    search.store(_kf(keyframes[0]), np.eye(4))
    for k in keyframes[1:]:
        search.join(T, graph, keep=lag - 1)
        search.submit(_kf(k), T, graph, (gaps or {}).get(k))
    search.join(T, graph)


def test_a_slow_search_does_not_hold_up_the_next_keyframe() -> None:
    """With lag 2 the join at keyframe 20 takes keyframe 10's search and leaves keyframe 20's running."""
    release = threading.Event()
    det = _Detector({10: [0], 20: [0]}, hold={20: release})
    search, graph, T = _search(True, 2, det, min_between=0), _Graph(), [np.eye(4)] * 30
    try:
        search.store(_kf(0), np.eye(4))
        search.submit(_kf(10), T, graph)
        search.submit(_kf(20), T, graph)  # (held in the detector until released)
        assert search.join(T, graph, keep=1) is True
        assert graph.loops == [(0, 10)] and search.pending == 1
        release.set()
        assert search.join(T, graph) is True
        assert graph.loops == [(0, 10), (0, 20)] and search.pending == 0
    finally:
        release.set()
        search.release()


def test_submit_refuses_more_searches_than_the_lag() -> None:
    release = threading.Event()
    search, graph, T = _search(True, 2, _Detector({}, hold={10: release})), _Graph(), [np.eye(4)] * 30
    try:
        search.store(_kf(0), np.eye(4))
        search.submit(_kf(10), T, graph)
        search.submit(_kf(20), T, graph)
        with pytest.raises(RuntimeError, match="2 searches pending"):
            search.submit(_kf(30), T, graph)
    finally:
        release.set()
        search.release()


@pytest.mark.parametrize("lag", [2, 3, 5])
def test_closures_after_a_closure_are_the_synchronous_ones(lag: int) -> None:
    """``loops.min_keyframes_between_closures``: whether a keyframe searches is decided in the searches' own order,
    so a lagged search skips the keyframes after a closure exactly as the synchronous order does (none is searched
    and then dropped)."""
    keyframes = list(range(0, 100, 10))
    closures = {30: [0], 40: [0], 50: [10], 70: [0], 80: [10], 90: [20]}
    graphs = {}
    for name, threaded, n in (("sync", False, 1), ("lagged", True, lag)):
        det, graph = _Detector(closures), _Graph()
        search = _search(threaded, n, det, min_between=3)
        _run(search, keyframes, n, graph)
        search.release()
        graphs[name] = (graph.loops, det.searched)
    # Synchronous: 30 closes; 40, 50, 60 are not searched; 70 closes; 80, 90 are not searched.
    assert graphs["sync"] == ([(0, 30), (0, 70)], [10, 20, 30, 70])
    assert graphs["lagged"] == graphs["sync"]


class _Gate:
    """Rejects the loop factors into the keyframes in ``reject``; admits the others with their covariance."""

    def __init__(self, reject: set[int]) -> None:
        self.reject = reject

    def admit(self, kind, i, j, T_i_j, cov):  # noqa: ANN001, ANN201
        return None if j in self.reject else cov


@pytest.mark.parametrize(("threaded", "lag"), [(False, 1), (True, 2), (True, 4)])
def test_closures_the_gate_rejects_hold_back_the_next_searches_too(threaded: bool, lag: int) -> None:
    """With loops tested by the chain gate: keyframe 30's closure is found and rejected, and still counts as the last
    closure for ``min_keyframes_between_closures`` (the search order cannot wait for the gate): 40-60 are not
    searched, 70's closure enters the graph. The same at any lag."""
    det, graph = _Detector({30: [0], 40: [0], 70: [0]}), _Graph()
    search = _search(threaded, lag, det, min_between=3)
    search.gate = _Gate({30})  # type: ignore[assignment]
    _run(search, list(range(0, 100, 10)), lag, graph)
    search.release()
    assert det.searched == [10, 20, 30, 70]
    assert graph.loops == [(0, 70)]


def test_a_search_gets_the_estimates_of_keyframes_not_joined_yet() -> None:
    """The detector's keyframes after the last joined search, plus the pending ones: keyframe 30's search is
    given keyframe 20's estimate although 20's search (which stores it) was not joined when 30 was submitted."""
    det = _Detector({})
    search = _search(True, 2, det, min_between=0)
    _run(search, [0, 10, 20, 30], 2, _Graph())
    search.release()
    assert det.estimates_seen[30] == [0, 10, 20, 30]


@pytest.mark.parametrize(("threaded", "lag"), [(False, 1), (True, 2), (True, 4)])
def test_after_a_gap_the_next_keyframes_look_for_the_place_before_it(threaded: bool, lag: int) -> None:
    """``loops.relocalize_keyframes`` 3: keyframe 50 ends a gap that started at frame 45. It and the next keyframes
    are searched against the keyframes before frame 45 until one closes a loop: 60 does. 70 and 80 are then within
    ``min_keyframes_between_closures`` of 60's closure and not searched, 90 searches as usual. The same at any
    lag: 70 was submitted before 60's closure was joined, but searches only after 60's search."""
    det, graph = _Detector({30: [0], 60: [40], 70: [40], 90: [0]}), _Graph()
    cfg_search = _search(threaded, lag, det, min_between=2)
    cfg_search.config.loops.relocalize_keyframes = 3
    _run(cfg_search, [0, 10, 20, 30, 40, 50, 60, 70, 80, 90], lag, graph, gaps={50: 45})
    cfg_search.release()
    assert det.relocalized == {50: 45, 60: 45}
    assert det.searched == [10, 20, 30, 50, 60, 90]
    assert graph.loops == [(0, 30), (40, 60), (0, 90)]


@pytest.mark.parametrize(("threaded", "lag"), [(False, 1), (True, 2), (True, 3)])
def test_keyframes_close_behind_the_last_search_are_stored_not_searched(threaded: bool, lag: int) -> None:
    """``loops.min_frames_between_searches`` 6: with a keyframe every 3 frames, every other one searches (by frame
    index, whatever the lag); all are stored. After the gap that starts at frame 20, keyframes 24 and 27 relocalize
    (searches of their own, whatever the spacing); 24's search does not move the spacing (30 searches, 33 not)."""
    det = _Detector({})
    search = _search(threaded, lag, det, min_between=0)
    search.config.loops.min_frames_between_searches = 6
    search.config.loops.relocalize_keyframes = 2
    keyframes = list(range(0, 40, 3))  # 0, 3, ..., 39
    _run(search, keyframes, lag, _Graph(), gaps={24: 20})
    search.release()
    assert det.searched == [3, 9, 15, 21, 24, 27, 30, 36]
    assert det.relocalized == {24: 20, 27: 20}
    assert sorted(det.keyframes) == keyframes


def test_no_spacing_searches_at_every_keyframe() -> None:
    det = _Detector({})
    search = _search(False, 1, det, min_between=0)
    search.config.loops.min_frames_between_searches = 0
    _run(search, [0, 1, 2, 3], 1, _Graph())
    search.release()
    assert det.searched == [1, 2, 3]


def test_a_keyframe_not_searched_says_why(caplog: pytest.LogCaptureFixture) -> None:
    """The debug log names the rule that held a keyframe back: 20 closes, 30 is within a keyframe of it, 33 is
    13 frames after the last search, 20's (30 was held back, so it does not count as one)."""
    det = _Detector({20: [0]})
    search = _search(True, 2, det, min_between=1)
    search.config.loops.min_frames_between_searches = 15
    with caplog.at_level("DEBUG", logger="cemslam.slam.loop_search"):
        _run(search, [0, 20, 30, 33, 40], 2, _Graph())
    search.release()
    assert det.searched == [20, 40]
    said = [r.getMessage() for r in caplog.records if "not searched" in r.getMessage()]
    assert said == ["keyframe 30 stored, not searched: within 1 keyframes of the last closure",
                    "keyframe 33 stored, not searched: fewer than 15 frames after the last search"]
