"""Tests of `cemslam.backend.segments`: compact segment storage, local segment solves, frame recovery."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.graph_config import PoseGraphConfig
from cemslam.backend.segments import Measurement, SegmentStore, recover_frames, solve_segment
from cemslam.geometry.lie import hat, se3_exp, se3_inv

CFG = PoseGraphConfig(robust_kernel="none")


def _adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint (6, 6) of T for [v, omega] twists: ``T exp(xi) T^-1 = exp(Ad xi)``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = R
    A[:3, 3:] = hat(t) @ R
    return A


def _cov(seed: int) -> np.ndarray:
    A = np.random.default_rng(seed).normal(size=(6, 6)) * 0.01
    cov = A @ A.T + 1e-4 * np.eye(6)
    return 0.5 * (cov + cov.T)


def test_segment_store_round_trip() -> None:
    store = SegmentStore()
    T1, T2 = se3_exp([0.1, 0, 0, 0, 0, 0.1]), se3_exp([0.2, 0.1, 0, 0, 0.05, 0.2])
    f1 = [Measurement(0, 1, T1, _cov(1), True), Measurement(1, 2, se3_inv(T1) @ T2, _cov(2), False)]
    store.add(0, 2, [1], [T1], f1)
    f2 = [Measurement(2, 3, T1, _cov(3), True), Measurement(3, 4, T1, _cov(4), True), Measurement(4, 5, T1, _cov(5), False)]
    store.add(2, 5, [3, 4], [T1, T1 @ T1], f2)
    assert len(store) == 2
    a, b = list(store)
    assert (a.base, a.end, a.poses.tolist()) == (0, 2, [1]) and (b.base, b.end, b.poses.tolist()) == (2, 5, [3, 4])
    for seg, factors in ((a, f1), (b, f2)):
        got = seg.measurements()
        assert len(got) == len(factors)
        for g, f in zip(got, factors, strict=True):
            assert (g.i, g.j, g.robust) == (f.i, f.j, f.robust)
            assert np.array_equal(g.T, f.T) and np.array_equal(g.cov, f.cov)  # float64, exact
    # Inner poses are stored float32 and re-orthonormalised on the way out.
    P = b.pose(1)
    assert np.max(np.abs(P - T1 @ T1)) < 1e-6
    assert np.max(np.abs(P[:3, :3].T @ P[:3, :3] - np.eye(3))) < 1e-14 and np.array_equal(P[3], [0, 0, 0, 1])


def test_solve_segment_chain_and_marginal() -> None:
    """Exact measurements: the solution is their composition; the end's marginal is the propagated covariance."""
    T01 = se3_exp([0.3, -0.1, 0.05, 0.02, 0.1, -0.05])
    T12 = se3_exp([0.2, 0.1, -0.1, -0.1, 0.05, 0.2])
    C1, C2 = _cov(10), _cov(11)
    factors = [Measurement(0, 1, T01, C1, False), Measurement(1, 2, T12, C2, False)]
    init = {1: T01 @ se3_exp([0.01, 0, 0, 0, 0.01, 0]), 2: T01 @ T12 @ se3_exp([0, 0.02, 0, 0.01, 0, 0])}
    poses, cov = solve_segment(CFG, 0, init, factors, None, marginal_of=2)
    assert sorted(poses) == [1, 2]
    np.testing.assert_allclose(poses[1], T01, atol=1e-9)
    np.testing.assert_allclose(poses[2], T01 @ T12, atol=1e-9)
    # T_0_2 exp(d) = T01 exp(d1) T12 exp(d2)  =>  d = Ad(T12^-1) d1 + d2.
    A = _adjoint(se3_inv(T12))
    np.testing.assert_allclose(cov, A @ C1 @ A.T + C2, rtol=1e-6, atol=1e-12)
    poses, cov = solve_segment(CFG, 0, init, factors, None)
    assert cov is None


def test_solve_segment_with_fixed_end_splits_the_disagreement() -> None:
    """Both ends fixed, equal covariances, pure translations: the middle pose lands halfway."""
    step = se3_exp([0.1, 0, 0, 0, 0, 0])
    factors = [Measurement(0, 1, step, 1e-4 * np.eye(6), False), Measurement(1, 2, step, 1e-4 * np.eye(6), False)]
    T_0_2 = se3_exp([0.3, 0, 0, 0, 0, 0])  # 0.1 m longer than the measurements say
    poses, _ = solve_segment(CFG, 0, {1: step}, factors, (2, T_0_2))
    assert sorted(poses) == [1]
    np.testing.assert_allclose(poses[1], se3_exp([0.15, 0, 0, 0, 0, 0]), atol=1e-9)


def test_recover_frames_places_segments_between_their_keyframes() -> None:
    step = se3_exp([0.1, 0.0, 0.0, 0.0, 0.0, 0.05])
    store = SegmentStore()
    store.add(0, 2, [1], [step], [Measurement(0, 1, step, 1e-4 * np.eye(6), False),
                                  Measurement(1, 2, step, 1e-4 * np.eye(6), False)])
    store.add(5, 7, [6], [step], [Measurement(5, 6, step, 1e-4 * np.eye(6), False),
                                  Measurement(6, 7, step, 1e-4 * np.eye(6), False)])
    T_w0 = se3_exp([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    kept = {0: T_w0, 2: T_w0 @ step @ step, 5: np.eye(4)}  # 7 missing: its segment is left out
    out = recover_frames(CFG, store, kept)
    assert list(out) == [0, 1, 2, 5]
    assert np.array_equal(out[0], kept[0]) and np.array_equal(out[2], kept[2])  # (copied exactly)
    np.testing.assert_allclose(out[1], T_w0 @ step, atol=1e-9)


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_solve_segment_robust_kernel_downweights_an_outlier(kernel: str) -> None:
    """Two parallel measurements of one step, one 1 m off: the robust solve stays near the good one."""
    good, bad = se3_exp([0.1, 0, 0, 0, 0, 0]), se3_exp([1.1, 0, 0, 0, 0, 0])
    cov = 1e-4 * np.eye(6)
    factors = [Measurement(0, 1, good, cov, True), Measurement(0, 1, good, cov, True), Measurement(0, 1, bad, cov, True)]
    poses, _ = solve_segment(PoseGraphConfig(robust_kernel=kernel), 0, {1: good}, factors, None)
    plain, _ = solve_segment(CFG, 0, {1: good}, factors, None)
    assert abs(plain[1][0, 3] - 0.1 - 1.0 / 3.0) < 1e-6  # Gaussian: the mean of the three
    assert abs(poses[1][0, 3] - 0.1) < 0.05
