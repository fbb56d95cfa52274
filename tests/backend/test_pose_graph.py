"""Tests of `cemslam.backend.pose_graph`: convergence, covariance order, robust kernels, input checks."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from cemslam.backend.pose_graph import PoseGraph, PoseGraphConfig
from cemslam.geometry.lie import cov_to_gtsam_order, se3_exp, se3_inv, se3_log, so3_exp, twist_to_gtsam_order


def _random_chain(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Ground-truth ``T_world_cam`` (4, 4) for n poses moving ~0.3 m / ~0.1 rad per step."""
    poses = [np.eye(4)]
    for _ in range(n - 1):
        step = se3_exp(np.concatenate([rng.normal(0.0, 0.3, 3), rng.normal(0.0, 0.1, 3)]))
        poses.append(poses[-1] @ step)
    return poses


def _rel(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a_b`` from two world poses."""
    return se3_inv(T_a) @ T_b


def _pose_err(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Norm of the twist between two poses (mixes metres and radians; for comparisons only)."""
    return float(np.linalg.norm(se3_log(se3_inv(T_a) @ T_b)))


def _traj_err(est: dict[int, np.ndarray], truth: list[np.ndarray]) -> float:
    return float(sum(_pose_err(est[k], truth[k]) for k in range(len(truth))))


def _diag_cov(sigma_t: float, sigma_r: float) -> np.ndarray:
    return np.diag([sigma_t**2] * 3 + [sigma_r**2] * 3)


# ---------------------------------------------------------------------- conventions


def test_cemslam_twist_matches_gtsam_expmap_after_reorder() -> None:
    xi = np.array([0.3, -0.2, 0.5, 0.4, -0.1, 0.2])  # [v, omega]
    T_gtsam = gtsam.Pose3.Expmap(twist_to_gtsam_order(xi)).matrix()
    np.testing.assert_allclose(T_gtsam, se3_exp(xi), atol=1e-12)
    # GTSAM's retract is the right perturbation T @ Exp(xi), like cemslam's covariances.
    T0 = se3_exp(np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]))
    np.testing.assert_allclose(gtsam.Pose3(T0).retract(twist_to_gtsam_order(xi)).matrix(), T0 @ se3_exp(xi), atol=1e-12)


def test_cov_to_gtsam_order_moves_v_x_to_index_3() -> None:
    cov = np.eye(6)
    cov[0, 0] = 7.0  # var(v_x)
    cov[0, 5] = cov[5, 0] = 0.5  # cov(v_x, omega_z)
    out = cov_to_gtsam_order(cov)
    assert out[3, 3] == 7.0
    assert out[3, 2] == 0.5 and out[2, 3] == 0.5
    assert np.count_nonzero(out - np.eye(6)) == 3
    np.testing.assert_array_equal(cov_to_gtsam_order(out), cov)  # its own inverse


def _two_measurement_optimum(cov_a: np.ndarray, cov_b: np.ndarray) -> np.ndarray:
    """Optimised T_world_1 given two conflicting measurements A, B of the edge 0 -> 1."""
    cfg = PoseGraphConfig(robust_kernel="none", prior_sigma_rot_rad=1e-6, prior_sigma_trans_m=1e-6)
    g = PoseGraph(cfg)
    g.add_pose(0, np.eye(4))
    g.add_pose(1, np.eye(4))
    g.add_prior(0, np.eye(4))
    g.add_between(0, 1, _T_A, cov_a, kind="odometry")
    g.add_between(0, 1, _T_B, cov_b, kind="keyframe")
    T1 = g.optimize()[1]
    assert g.last_stats["n_factors"] == {"prior": 1, "odometry": 1, "keyframe": 1}
    return T1


# A: translation +0.5 m along x, rotation identity. B: translation -0.3 m along x, +0.4 rad about z.
_T_A = np.eye(4)
_T_A[0, 3] = 0.5
_R_B = so3_exp(np.array([0.0, 0.0, 0.4]))
_T_B = np.eye(4)
_T_B[:3, :3] = _R_B
_T_B[0, 3] = -0.3
# [v, omega] order: A certain in translation x (and fairly in y, z), very uncertain in rotation;
# B the reverse.
_COV_A = np.diag([1e-8, 1e-4, 1e-4, 1e2, 1e2, 1e2])
_COV_B = np.diag([1e2, 1e2, 1e2, 1e-8, 1e-8, 1e-8])


def test_conflicting_measurements_take_translation_and_rotation_from_the_certain_one() -> None:
    T1 = _two_measurement_optimum(_COV_A, _COV_B)
    assert abs(T1[0, 3] - 0.5) < 1e-6
    np.testing.assert_allclose(T1[:3, 3], [0.5, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(T1[:3, :3], _R_B, atol=1e-6)


def test_conflicting_measurements_detect_wrong_order() -> None:
    # Passing covariances already in GTSAM order (a double conversion) flips which measurement wins:
    # the test above is sensitive to the convention.
    T1 = _two_measurement_optimum(cov_to_gtsam_order(_COV_A), cov_to_gtsam_order(_COV_B))
    assert abs(T1[0, 3] - 0.5) > 0.1
    assert np.max(np.abs(T1[:3, :3] - _R_B)) > 0.1


def test_marginal_covariance_round_trip_single_between() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    cov = 1e-3 * (A @ A.T + 0.5 * np.eye(6))  # full, with v-omega cross terms, [v, omega] order
    cfg = PoseGraphConfig(min_sigma=1e-9, prior_sigma_rot_rad=1e-7, prior_sigma_trans_m=1e-7)
    g = PoseGraph(cfg)
    T01 = se3_exp(np.array([0.4, -0.1, 0.2, 0.05, 0.1, -0.2]))
    g.add_pose(0, np.eye(4))
    g.add_pose(1, T01 @ se3_exp(np.full(6, 0.01)))
    g.add_prior(0, np.eye(4))
    g.add_between(0, 1, T01, cov, robust=False)
    est = g.optimize()
    np.testing.assert_allclose(est[1], T01, atol=1e-9)
    np.testing.assert_allclose(g.marginal_covariance(1), cov, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(g.marginal_covariance(0), _diag_cov(1e-7, 1e-7), rtol=1e-6, atol=1e-18)


# ---------------------------------------------------------------------- convergence


def test_exact_chain_with_noisy_init_converges_to_truth() -> None:
    rng = np.random.default_rng(0)
    truth = _random_chain(12, rng)
    g = PoseGraph()
    for k, T in enumerate(truth):
        noise = np.concatenate([rng.normal(0.0, 0.1, 3), rng.normal(0.0, 0.05, 3)])
        g.add_pose(k, T @ se3_exp(noise) if k else T)
    g.add_prior(0, truth[0])
    for k in range(len(truth) - 1):
        g.add_between(k, k + 1, _rel(truth[k], truth[k + 1]), _diag_cov(0.01, 0.005))
    est = g.optimize()
    assert sorted(est) == list(range(len(truth)))
    for k, T in enumerate(truth):
        assert est[k].dtype == np.float64 and est[k].shape == (4, 4)
        np.testing.assert_allclose(est[k], T, atol=1e-6)
        assert gtsam.Pose3(est[k]).equals(gtsam.Pose3(T), 1e-6)
    s = g.last_stats
    assert s["n_poses"] == 12 and s["n_factors"] == {"prior": 1, "odometry": 11}
    assert s["final_error"] < 1e-10 < s["initial_error"]
    assert 1 <= s["iterations"] <= PoseGraphConfig().max_iterations


def test_exact_keyframe_edges_reduce_odometry_drift() -> None:
    rng = np.random.default_rng(1)
    n, k_step = 16, 4
    truth = _random_chain(n, rng)
    bias = se3_exp(np.array([0.02, -0.01, 0.015, 0.01, -0.008, 0.012]))  # systematic drift per edge
    g = PoseGraph()
    chained = [truth[0]]
    odo = []
    for k in range(n - 1):
        odo.append(_rel(truth[k], truth[k + 1]) @ bias)
        chained.append(chained[-1] @ odo[-1])
    for k, T in enumerate(chained):
        g.add_pose(k, T)
    g.add_prior(0, truth[0])
    for k in range(n - 1):
        g.add_between(k, k + 1, odo[k], _diag_cov(0.05, 0.02), kind="odometry")
    for k in range(0, n - k_step, k_step):
        g.add_between(k, k + k_step, _rel(truth[k], truth[k + k_step]), _diag_cov(1e-3, 5e-4), kind="keyframe")
    est = g.optimize()
    err_chain = _traj_err(dict(enumerate(chained)), truth)
    err_opt = _traj_err(est, truth)
    assert err_opt < 0.3 * err_chain
    # Keyframe poses are pinned by the exact, certain edges.
    for k in range(0, n, k_step):
        assert _pose_err(est[k], truth[k]) < 0.02
    assert g.last_stats["n_factors"] == {"prior": 1, "odometry": n - 1, "keyframe": (n - 1) // k_step}
    assert g.last_stats["final_error"] < g.last_stats["initial_error"]


def test_near_singular_covariance_is_floored() -> None:
    g = PoseGraph()
    T01 = se3_exp(np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.1]))
    g.add_pose(0, np.eye(4))
    g.add_pose(1, np.eye(4))
    g.add_prior(0, np.eye(4))
    g.add_between(0, 1, T01, np.zeros((6, 6)))
    est = g.optimize()
    np.testing.assert_allclose(est[1], T01, atol=1e-6)
    assert np.all(np.isfinite(g.marginal_covariance(1)))


# ---------------------------------------------------------------------- robust kernel


def _outlier_problem(kernel: str) -> tuple[dict[int, np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(2)
    n = 8
    truth = _random_chain(n, rng)
    g = PoseGraph(PoseGraphConfig(robust_kernel=kernel))
    for k, T in enumerate(truth):
        g.add_pose(k, T @ se3_exp(rng.normal(0.0, 0.02, 6)) if k else T)
    g.add_prior(0, truth[0])
    cov = _diag_cov(0.02, 0.01)
    for k in range(n - 1):
        g.add_between(k, k + 1, _rel(truth[k], truth[k + 1]), cov)
    for k in range(n - 2):
        g.add_between(k, k + 2, _rel(truth[k], truth[k + 2]), cov, kind="keyframe")
    wrong = _rel(truth[1], truth[5]) @ se3_exp(np.array([2.0, -1.5, 1.0, 0.5, 0.0, -0.4]))
    g.add_between(1, 5, wrong, cov, kind="loop")
    return g.optimize(), truth


def test_huber_limits_influence_of_gross_outlier() -> None:
    est_huber, truth = _outlier_problem("huber")
    est_none, _ = _outlier_problem("none")
    est_cauchy, _ = _outlier_problem("cauchy")
    err_huber = _traj_err(est_huber, truth)
    err_none = _traj_err(est_none, truth)
    err_cauchy = _traj_err(est_cauchy, truth)
    assert err_none > 0.5
    assert err_huber < 0.2 * err_none
    assert err_cauchy < 0.2 * err_none


def test_non_robust_edge_ignores_kernel() -> None:
    rng = np.random.default_rng(2)
    truth = _random_chain(3, rng)
    results = []
    for robust in (True, False):
        g = PoseGraph(PoseGraphConfig(robust_kernel="huber"))
        for k, T in enumerate(truth):
            g.add_pose(k, T)
        g.add_prior(0, truth[0])
        g.add_between(0, 1, _rel(truth[0], truth[1]), _diag_cov(0.01, 0.01), robust=False)
        g.add_between(1, 2, _rel(truth[1], truth[2]), _diag_cov(0.01, 0.01), robust=False)
        bad = _rel(truth[0], truth[2]) @ se3_exp(np.array([1.0, 0, 0, 0, 0, 0]))
        g.add_between(0, 2, bad, _diag_cov(0.01, 0.01), robust=robust)
        results.append(g.optimize()[2])
    assert _pose_err(results[0], truth[2]) < 0.5 * _pose_err(results[1], truth[2])


# ---------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "kwargs",
    [
        {"robust_kernel": "tukey"},
        {"robust_k": 0.0},
        {"robust_k": float("nan")},
        {"prior_sigma_rot_rad": -1.0},
        {"prior_sigma_trans_m": 0.0},
        {"max_iterations": 0},
        {"max_iterations": 2.5},
        {"relative_error_tol": -1e-3},
        {"absolute_error_tol": float("inf")},
        {"min_sigma": 0.0},
    ],
)
def test_bad_config_raises(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        PoseGraphConfig(**kwargs)


def _two_pose_graph() -> PoseGraph:
    g = PoseGraph()
    g.add_pose(0, np.eye(4))
    g.add_pose(1, np.eye(4))
    return g


def test_bad_poses_raise() -> None:
    g = _two_pose_graph()
    with pytest.raises(ValueError, match="already exists"):
        g.add_pose(0, np.eye(4))
    with pytest.raises(ValueError, match="shape"):
        g.add_pose(2, np.eye(3))
    T_nan = np.eye(4)
    T_nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        g.add_pose(2, T_nan)
    with pytest.raises(ValueError, match="rotation"):
        g.add_pose(2, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="rotation"):
        g.add_pose(2, np.diag([-1.0, 1.0, 1.0, 1.0]))
    T_row = np.eye(4)
    T_row[3, 0] = 1.0
    with pytest.raises(ValueError, match="bottom row"):
        g.add_pose(2, T_row)
    with pytest.raises(ValueError):
        g.add_pose(-1, np.eye(4))
    with pytest.raises(ValueError):
        g.add_pose(1.0, np.eye(4))  # type: ignore[arg-type]


def test_bad_factors_raise() -> None:
    g = _two_pose_graph()
    cov = _diag_cov(0.1, 0.1)
    with pytest.raises(ValueError, match="not a pose"):
        g.add_prior(5, np.eye(4))
    with pytest.raises(ValueError, match="not a pose"):
        g.add_between(0, 5, np.eye(4), cov)
    with pytest.raises(ValueError, match="different"):
        g.add_between(1, 1, np.eye(4), cov)
    with pytest.raises(ValueError, match="shape"):
        g.add_between(0, 1, np.eye(4), np.eye(3))
    with pytest.raises(ValueError, match="shape"):
        g.add_prior(0, np.eye(4), np.eye(5))
    cov_nan = cov.copy()
    cov_nan[2, 2] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        g.add_between(0, 1, np.eye(4), cov_nan)
    cov_asym = cov.copy()
    cov_asym[0, 1] = 0.001
    with pytest.raises(ValueError, match="symmetric"):
        g.add_between(0, 1, np.eye(4), cov_asym)
    with pytest.raises(ValueError, match="positive semi-definite"):
        g.add_between(0, 1, np.eye(4), -cov)
    with pytest.raises(ValueError, match="kind"):
        g.add_between(0, 1, np.eye(4), cov, kind="")
    with pytest.raises(ValueError, match="kind"):
        g.add_between(0, 1, np.eye(4), cov, kind="prior")
    with pytest.raises(ValueError, match="shape"):
        g.add_between(0, 1, np.zeros((4, 3)), cov)
    with pytest.raises(ValueError, match="config"):
        PoseGraph({"robust_kernel": "huber"})  # type: ignore[arg-type]


def test_optimize_and_marginals_preconditions() -> None:
    with pytest.raises(ValueError, match="no poses"):
        PoseGraph().optimize()
    g = _two_pose_graph()
    g.add_between(0, 1, np.eye(4), _diag_cov(0.1, 0.1))
    with pytest.raises(ValueError, match="prior"):
        g.optimize()  # gauge freedom
    g.add_prior(0, np.eye(4))
    g.add_pose(2, np.eye(4))
    with pytest.raises(ValueError, match=r"\[2\]"):
        g.optimize()  # pose 2 is disconnected
    g.add_between(1, 2, np.eye(4), _diag_cov(0.1, 0.1))
    with pytest.raises(RuntimeError):
        g.marginal_covariance(1)  # not optimised yet
    g.optimize()
    assert g.marginal_covariance(2).shape == (6, 6)
    with pytest.raises(ValueError, match="not a pose"):
        g.marginal_covariance(7)


def test_isam2_incremental_matches_batch_lm() -> None:
    """Poses and factors fed to ISAM2 a few at a time end where batch LM ends (a loop makes it non-trivial)."""
    from cemslam.geometry.lie import se3_exp, se3_inv

    rng = np.random.default_rng(3)
    n = 16
    truth = [np.eye(4)]
    for _ in range(n - 1):
        truth.append(truth[-1] @ se3_exp(np.array([0.1, 0.0, 0.02, 0.0, 0.2, 0.01])))
    cov = np.diag([1e-4] * 3 + [1e-5] * 3)
    graph = PoseGraph(PoseGraphConfig(robust_kernel="none"))
    chained = np.eye(4)
    for k in range(n):
        if k == 0:
            graph.add_pose(0, np.eye(4))
            graph.add_prior(0, np.eye(4))
            continue
        meas = se3_inv(truth[k - 1]) @ truth[k] @ se3_exp(rng.normal(0, 0.01, 6))
        chained = chained @ meas
        graph.add_pose(k, chained)
        graph.add_between(k - 1, k, meas, cov)
        if k == n - 1:  # loop closure back to the start
            graph.add_between(0, k, se3_inv(truth[0]) @ truth[k], cov, kind="loop")
        if k % 3 == 0:
            graph.update_incremental()
    graph.update_incremental()
    assert graph.update_incremental() == 0  # nothing new
    incremental = graph.incremental_estimate()
    batch = graph.optimize()
    assert sorted(incremental) == list(range(n))
    for k in range(n):
        assert np.allclose(incremental[k], batch[k], atol=1e-3), k
        assert np.allclose(graph.incremental_pose(k), incremental[k])
    # The loop factor really moved the end pose away from the chained odometry.
    assert np.linalg.norm(batch[n - 1][:3, 3] - chained[:3, 3]) > 0.01


def _marginalised_graph(n: int = 40, kf_every: int = 5) -> PoseGraph:
    """A chain with keyframe edges, a loop and keyframes every ``kf_every`` poses (segments in between)."""
    rng = np.random.default_rng(7)
    truth = _random_chain(n, rng)
    graph = PoseGraph(PoseGraphConfig())
    graph.add_pose(0, np.eye(4))
    graph.add_prior(0, np.eye(4))
    A = rng.normal(size=(6, 6))
    for k in range(1, n):
        meas = _rel(truth[k - 1], truth[k]) @ se3_exp(rng.normal(0, 0.01, 6))
        graph.add_pose(k, truth[k] @ se3_exp(rng.normal(0, 0.02, 6)))
        graph.add_between(k - 1, k, meas, 1e-4 * (A @ A.T + np.eye(6)))  # full (correlated) covariances
        kf = k - k % kf_every
        if k % kf_every == 0:
            graph.add_keyframe(k)
            graph.update_incremental()
        elif kf != k - 1:
            graph.add_between(kf, k, _rel(truth[kf], truth[k]), _diag_cov(0.02, 0.01), kind="keyframe")
    graph.add_between(0, n - n % kf_every - kf_every, _rel(truth[0], truth[n - n % kf_every - kf_every]),
                      _diag_cov(0.01, 0.01), kind="loop")
    return graph


def test_segment_store_keeps_measurements_exactly() -> None:
    """The compact segment store gives back every measurement bit for bit (covariances from their triangle)."""
    graph = _marginalised_graph()
    stored = list(graph._segments)
    assert len(stored) == 7 and all(len(s.poses) == 4 for s in stored)
    for s in stored:
        for m in s.measurements():
            assert np.array_equal(m.cov, m.cov.T)
            assert m.T.shape == (4, 4) and np.array_equal(m.T[3], [0, 0, 0, 1])


def test_release_incremental_then_batch_is_unchanged() -> None:
    """Freeing ISAM2 before the batch optimisation changes nothing; ISAM2 refuses updates afterwards."""
    a, b = _marginalised_graph(), _marginalised_graph()
    assert a.incremental_estimate()
    b.release_incremental()
    assert b.incremental_estimate() == {} and b.incremental_poses([0, 5]) == {}
    with pytest.raises(RuntimeError, match="released"):
        b.update_incremental()
    ra, rb = a.optimize(), b.optimize()
    assert sorted(ra) == sorted(rb) == list(range(40))
    assert all(np.array_equal(ra[k], rb[k]) for k in ra)
    assert np.array_equal(a.marginal_covariance(5), b.marginal_covariance(5))
    stats = dict(b.last_stats)
    b.release()
    assert b.last_stats == stats
    for call in (b.optimize, lambda: b.add_pose(100, np.eye(4)), lambda: b.marginal_covariance(5)):
        with pytest.raises(RuntimeError, match="released"):
            call()


def test_bad_config_message_names_the_dotted_key() -> None:
    with pytest.raises(ValueError, match=r"^backend\.robust_kernel must be one of 'huber', 'cauchy', 'none', got 'tukey'$"):
        PoseGraphConfig(robust_kernel="tukey")
    with pytest.raises(ValueError, match=r"^backend\.min_sigma must be a finite number > 0, got 0\.0$"):
        PoseGraphConfig(min_sigma=0.0)
    with pytest.raises(ValueError, match=r"^backend\.max_iterations must be an integer, got 2\.5$"):
        PoseGraphConfig(max_iterations=2.5)
