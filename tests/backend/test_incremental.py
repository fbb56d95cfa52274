"""Tests of `cemslam.backend.incremental`: ISAM2 fed in batches, queries, release."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from cemslam.backend.gtsam_convert import from_pose3, to_pose3
from cemslam.backend.incremental import IncrementalSolver
from cemslam.geometry.lie import se3_exp

NOISE = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)


def _chain(n: int) -> list[np.ndarray]:
    step = se3_exp([0.1, 0.0, 0.02, 0.0, 0.05, 0.01])
    poses = [se3_exp([1.0, -1.0, 0.5, 0.1, 0.0, 0.2])]
    for _ in range(n - 1):
        poses.append(poses[-1] @ step)
    return poses


def test_batches_give_the_exact_chain() -> None:
    truth = _chain(5)
    inc = IncrementalSolver()
    assert inc.estimate() is None and inc.poses([0]) == {} and inc.pose(0) is None
    inc.add_value(0, to_pose3(truth[0]))
    inc.add_factor(gtsam.PriorFactorPose3(X(0), to_pose3(truth[0]), NOISE))
    assert inc.update() == 1
    for k in range(1, 5):
        inc.add_value(k, to_pose3(truth[k] @ se3_exp([0.01, 0, 0, 0, 0.01, 0])))  # a perturbed start
        inc.add_factor(gtsam.BetweenFactorPose3(X(k - 1), X(k), to_pose3(np.linalg.inv(truth[k - 1]) @ truth[k]), NOISE))
        assert inc.update() == 1
    assert inc.update() == 0  # nothing queued
    got = inc.poses([0, 2, 4, 99])
    assert sorted(got) == [0, 2, 4]
    for k, T in got.items():
        np.testing.assert_allclose(T, truth[k], atol=1e-6)
        np.testing.assert_allclose(inc.pose(k), T, atol=1e-12)
    assert inc.pose(99) is None
    assert inc.estimate().size() == 5


def test_release_frees_and_refuses() -> None:
    inc = IncrementalSolver()
    inc.add_value(0, to_pose3(np.eye(4)))
    inc.add_factor(gtsam.PriorFactorPose3(X(0), to_pose3(np.eye(4)), NOISE))
    inc.update()
    inc.release()
    assert inc.released and inc.estimate() is None and inc.poses([0]) == {} and inc.pose(0) is None
    inc.add_value(1, to_pose3(np.eye(4)))  # ignored once released
    with pytest.raises(RuntimeError, match="released"):
        inc.update()


def _noisy_between(rng: np.random.Generator, truth: list[np.ndarray], i: int, j: int) -> gtsam.BetweenFactorPose3:
    """A between-factor of the true relative pose with ~1 mm / 1 mrad of noise."""
    T_i_j = np.linalg.inv(truth[i]) @ truth[j] @ se3_exp(rng.normal(0.0, 1e-3, 6))
    return gtsam.BetweenFactorPose3(X(i), X(j), to_pose3(T_i_j), NOISE)


class _Graph:
    """What the pose graph does: each factor and value goes to the full graph and to the solvers' queues."""

    def __init__(self, *solvers: IncrementalSolver) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.solvers = solvers

    def value(self, k: int, T: np.ndarray) -> None:
        self.values.insert(X(k), to_pose3(T))
        for s in self.solvers:
            s.add_value(k, to_pose3(T))

    def factor(self, f: gtsam.NonlinearFactor) -> None:
        self.graph.add(f)
        for s in self.solvers:
            s.add_factor(f)

    def update(self) -> None:
        for s in self.solvers:
            s.update(self.graph)

    def batch(self) -> gtsam.Values:
        return gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, gtsam.LevenbergMarquardtParams()).optimize()


def _grow(g: _Graph, truth: list[np.ndarray], rng: np.random.Generator, ks: range, extra: int = 0) -> None:
    """Add poses ``ks`` with chain factors (and one factor from ``extra`` poses back, a model-like factor)."""
    for k in ks:
        g.value(k, truth[k] @ se3_exp(rng.normal(0.0, 3e-3, 6)))  # a perturbed start
        g.factor(_noisy_between(rng, truth, k - 1, k))
        if extra and k - extra >= 0:
            g.factor(_noisy_between(rng, truth, k - extra, k))
        g.update()


def _start(g: _Graph, truth: list[np.ndarray]) -> None:
    g.value(0, truth[0])
    g.factor(gtsam.PriorFactorPose3(X(0), to_pose3(truth[0]), NOISE))
    g.update()


def _windowed(window: int, truth: list[np.ndarray], rng: np.random.Generator, n: int, extra: int = 0
              ) -> tuple[IncrementalSolver, _Graph]:
    """A solver with ``window`` fed the prior and poses 1..n-1 of ``truth`` (see `_grow`)."""
    inc = IncrementalSolver(window=window)
    g = _Graph(inc)
    _start(g, truth)
    _grow(g, truth, rng, range(1, n), extra)
    return inc, g


def _max_diff(a: dict[int, np.ndarray], b: dict[int, np.ndarray]) -> float:
    assert sorted(a) == sorted(b)
    return max(float(np.abs(a[k] - b[k]).max()) for k in a)


def test_window_is_one_isam2_until_it_is_full() -> None:
    truth = _chain(12)
    rng = np.random.default_rng(3)
    bounded, unbounded = IncrementalSolver(window=12), IncrementalSolver()
    g = _Graph(bounded, unbounded)
    _start(g, truth)
    _grow(g, truth, rng, range(1, 12), extra=3)
    g.factor(_noisy_between(rng, truth, 1, 11))  # a loop inside the window
    g.update()
    assert bounded.restarts == 0 and bounded.batches == 0
    assert _max_diff(bounded.poses(range(12)), unbounded.poses(range(12))) == 0.0


def test_window_bounds_isam2_and_a_loop_behind_it_solves_the_full_graph() -> None:
    n, window = 40, 8
    truth = _chain(n)
    rng = np.random.default_rng(4)
    inc, g = _windowed(window, truth, rng, n - 1, extra=2)
    assert inc.restarts >= (n - 1 - window) // (window // 2) and inc.batches == 0
    # ISAM2 holds the window's free variables and the few frozen ones its factors reach, not the whole run.
    assert inc._isam.getLinearizationPoint().size() <= window + 2
    # Without loops, freezing the old poses moves the window's estimates a small fraction of the error: the
    # optimum of everything is 1.3e-4 away (an unbounded ISAM2 7e-5), the truth 1.1e-2 (seed 4).
    opt = g.batch()
    want = {k: from_pose3(opt.atPose3(X(k))) for k in range(n - 1)}
    assert _max_diff(inc.poses(range(n - 1)), want) < 1e-3 < 0.1 * _max_diff(want, {k: truth[k] for k in want})
    # A loop to pose 2, long frozen: one full solve, and every estimate is that optimum.
    _grow(g, truth, rng, range(n - 1, n))
    g.factor(_noisy_between(rng, truth, 2, n - 1))
    g.update()
    assert inc.batches == 1
    opt = g.batch()
    want = {k: from_pose3(opt.atPose3(X(k))) for k in range(n)}
    assert _max_diff(inc.poses(range(n)), want) < 1e-6
    assert max(float(np.abs(inc.pose(k) - want[k]).max()) for k in range(n)) < 1e-6
    est = inc.estimate()
    assert est.size() == n
    assert max(float(np.abs(from_pose3(est.atPose3(X(k))) - want[k]).max()) for k in range(n)) < 1e-6


def test_window_refuses_a_missing_graph_and_a_variable_behind_it() -> None:
    truth = _chain(6)
    inc, g = _windowed(2, truth, np.random.default_rng(5), 6)
    inc.add_value(0 if inc.pose(0) is None else 99, to_pose3(np.eye(4)))
    with pytest.raises(ValueError, match="full graph"):
        inc.update()
    late, g = _windowed(2, truth, np.random.default_rng(5), 6)
    late.add_value(1, to_pose3(np.eye(4)))  # (pose 1 is long frozen; a new variable must be newer)
    with pytest.raises(ValueError, match="before the window"):
        late.update(g.graph)
    with pytest.raises(ValueError, match="window"):
        IncrementalSolver(window=-1)


def test_a_full_solve_that_gauss_newton_cannot_do_falls_back_to_levenberg_marquardt(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def indeterminate(*args: object) -> None:
        raise RuntimeError("\nIndeterminate linear system detected while working near variable x3")

    n, window = 20, 4
    truth = _chain(n)
    rng = np.random.default_rng(6)
    inc, g = _windowed(window, truth, rng, n)
    monkeypatch.setattr(gtsam, "GaussNewtonOptimizer", indeterminate)
    g.factor(_noisy_between(rng, truth, 1, n - 1))  # a loop behind the window
    g.update()
    assert inc.batches == 1
    opt = g.batch()
    want = {k: from_pose3(opt.atPose3(X(k))) for k in range(n)}
    assert _max_diff(inc.poses(range(n)), want) < 1e-5
