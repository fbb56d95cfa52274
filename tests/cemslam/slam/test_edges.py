"""EdgeLog: a bounded window of recent edges, statistics over all of them."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.frontend.odometry import Odometry, TrackingQuality
from cemslam.geometry.lie import se3_exp
from cemslam.slam.edges import Edge, EdgeLog, fail_if_not_finite, is_finite, motion_size


def _edge(j: int, kind: str = "odometry", inliers: float = 0.5, iterations: int = 4, rms: float = 1.0) -> Edge:
    q = TrackingQuality(inlier_ratio=inliers, iterations=iterations, rms_residual_px=rms, ok=True)
    return Edge(j - 1, j, Odometry(np.eye(4), np.eye(6), q), kind)


def test_window_keeps_the_recent_edges_and_counts_all() -> None:
    log = EdgeLog(window=3)
    for j in range(1, 8):
        log.append(_edge(j))
    log.append(_edge(8, "keyframe"))
    assert len(log) == 3
    assert [e.j for e in log] == [6, 7, 8]
    assert [e.j for e in log[-2:]] == [7, 8]
    assert log[0].j == 6
    assert (log.count("odometry"), log.count("keyframe"), log.count("bridge")) == (7, 1, 0)


def test_window_is_at_least_two() -> None:
    log = EdgeLog(window=0)  # the tracker reads the last two edges of each frame
    for j in range(1, 5):
        log.append(_edge(j))
    assert [e.j for e in log] == [3, 4]


def test_summary_means_over_every_edge_of_a_kind() -> None:
    log = EdgeLog(window=2)
    log.append(_edge(1, inliers=0.2, iterations=2, rms=1.0))
    log.append(_edge(2, inliers=0.4, iterations=4, rms=float("nan")))  # no rms: left out of its mean
    log.append(_edge(3, inliers=float("nan"), iterations=6, rms=3.0))  # no inlier ratio: counts as 0
    log.append(_edge(4, "keyframe", inliers=1.0, iterations=10, rms=9.0))
    s = log.summary("odometry")
    assert s["mean_inlier_ratio"] == pytest.approx(0.6 / 3)
    assert s["mean_iterations"] == pytest.approx(4.0)
    assert s["mean_rms_residual_px"] == pytest.approx(2.0)
    assert s["background_fits"] == 0
    assert log.summary("keyframe") == {"mean_inlier_ratio": 1.0, "mean_iterations": 10.0, "mean_rms_residual_px": 9.0,
                                       "background_fits": 0, "moving_masks": 0, "moving_masks_dropped": 0,
                                       "from_prediction": 0}
    bridge = log.summary("bridge")
    counts = [bridge.pop(k) for k in ("background_fits", "moving_masks", "moving_masks_dropped", "from_prediction")]
    assert counts == [0, 0, 0, 0] and all(np.isnan(v) for v in bridge.values())


def test_summary_counts_the_background_fits() -> None:
    log = EdgeLog(window=1)
    for j, refit in enumerate([True, False, True], start=1):
        e = _edge(j)
        e.odometry.quality.background_fit = refit
        log.append(e)
    assert log.summary("odometry")["background_fits"] == 2


def test_summary_counts_the_moving_object_masks_kept_and_dropped() -> None:
    log = EdgeLog(window=1)
    for j, (kept, dropped) in enumerate([(0.2, False), (0.0, True), (0.0, False), (0.4, False), (0.0, True)], start=1):
        e = _edge(j)
        e.odometry.quality.dynamic_kept, e.odometry.quality.mover_mask_dropped = kept, dropped
        log.append(e)
    s = log.summary("odometry")
    assert (s["moving_masks"], s["moving_masks_dropped"]) == (2, 2)


def test_summary_counts_the_estimates_refined_from_the_prediction() -> None:
    log = EdgeLog(window=1)
    for j, prior in enumerate([True, False, True, True], start=1):
        e = _edge(j)
        e.odometry.quality.from_prior = prior
        log.append(e)
    assert log.summary("odometry")["from_prediction"] == 3


def test_drop_recent_keeps_the_statistics() -> None:
    log = EdgeLog(window=5)
    for j in range(1, 4):
        log.append(_edge(j, iterations=j))
    log.drop_recent()
    assert len(log) == 0 and list(log) == []
    assert log.count("odometry") == 3 and log.summary()["mean_iterations"] == pytest.approx(2.0)


def test_motion_size_and_finite() -> None:
    T = se3_exp(np.array([0.3, 0.0, 0.4, 0.0, 0.0, np.radians(10.0)]))
    dist, ang = motion_size(T)
    assert ang == pytest.approx(10.0)
    assert dist == pytest.approx(np.linalg.norm(T[:3, 3]))
    assert motion_size(np.eye(4)) == (0.0, 0.0)
    q = TrackingQuality()
    assert is_finite(Odometry(T, np.eye(6), q))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    assert not is_finite(Odometry(bad, np.eye(6), q))
    cov = np.eye(6)
    cov[5, 5] = np.inf
    assert not is_finite(Odometry(T, cov, q))


def test_a_non_finite_estimate_is_failed() -> None:
    good = Odometry(np.eye(4), np.eye(6), TrackingQuality(ok=True))
    fail_if_not_finite(good)
    assert good.quality.ok and good.quality.reason == ""
    cov = np.eye(6)
    cov[2, 2] = np.nan
    bad = Odometry(np.eye(4), cov, TrackingQuality(ok=True))
    fail_if_not_finite(bad)
    assert not bad.quality.ok and bad.quality.reason == "non-finite estimate"
    failed = Odometry(np.eye(4), cov, TrackingQuality(ok=False, reason="degenerate geometry"))
    fail_if_not_finite(failed)  # an earlier failure keeps its reason
    assert failed.quality.reason == "degenerate geometry"
