"""Tests for cemslam.evaluation.metrics: synthetic cases with known answers and a cross-check against evo."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from cemslam.errors import TrajectoryError
from cemslam.evaluation.metrics import (
    Stats,
    align_umeyama,
    ate,
    evaluate,
    format_metrics_table,
    rpe,
    rpe_pairs,
)
from cemslam.geometry.lie import make_T, se3_exp, so3_exp
from cemslam.geometry.trajectory import Trajectory, read_tum, write_tum

TOL = 1e-6


# --------------------------------------------------------------------------------------------------
# Synthetic fixtures
# --------------------------------------------------------------------------------------------------


def _smooth_gt(n: int = 120, hz: float = 30.0) -> Trajectory:
    """A smooth, non-planar trajectory at ``hz``: poses from a sinusoidal twist."""
    k = np.arange(n)
    poses = np.stack(
        [
            se3_exp(
                [
                    0.5 * np.sin(0.05 * i),
                    0.3 * np.cos(0.07 * i),
                    0.01 * i,
                    0.2 * np.sin(0.03 * i),
                    0.4 * np.cos(0.04 * i),
                    0.1 * np.sin(0.06 * i),
                ]
            )
            for i in k
        ]
    )
    return Trajectory(100.0 + k / hz, poses)


def _with_poses(traj: Trajectory, poses: np.ndarray) -> Trajectory:
    return Trajectory(traj.timestamps_s.copy(), poses)


G_WORLD = make_T(so3_exp([0.3, -0.2, 0.9]), [1.0, -2.0, 0.5])


def test_identical_trajectories_zero_error() -> None:
    gt = _smooth_gt()
    for align in ("se3", "sim3", "none"):
        a = ate(gt, gt, align=align)
        assert a.stats.rmse < 1e-9 and a.stats.max < 1e-9
        assert a.stats.n == len(gt)
        assert a.scale == pytest.approx(1.0, abs=1e-9)
    for delta, unit in ((1, "f"), (5, "f"), (1.0, "s")):
        r = rpe(gt, gt, delta, unit)
        assert r.trans.max < 1e-9
        assert r.rot_deg.max < 1e-5  # arccos near 1 is only ~1e-8 rad accurate


def test_rigidly_transformed_copy() -> None:
    gt = _smooth_gt()
    est = _with_poses(gt, G_WORLD @ gt.T_world_cam)
    a = ate(est, gt, align="se3")
    assert a.stats.rmse < 1e-9
    np.testing.assert_allclose(a.T_gt_est_alignment @ G_WORLD, np.eye(4), atol=1e-9)
    assert ate(est, gt, align="sim3").stats.rmse < 1e-9
    assert ate(est, gt, align="none").stats.rmse > 0.5
    # RPE is invariant to a change of world frame.
    r = rpe(est, gt)
    assert r.trans.max < 1e-9 and r.rot_deg.max < 1e-5


def test_scaled_copy_needs_sim3() -> None:
    gt = _smooth_gt()
    poses = gt.T_world_cam.copy()
    poses[:, :3, 3] *= 2.5
    est = _with_poses(gt, G_WORLD @ poses)
    a_sim3 = ate(est, gt, align="sim3")
    assert a_sim3.stats.rmse < 1e-9
    assert a_sim3.scale == pytest.approx(1 / 2.5, rel=1e-9)
    assert ate(est, gt, align="se3").stats.rmse > 0.01


def test_constant_per_frame_translation_offset() -> None:
    # gt moves 0.10 m per frame along x, est 0.11 m: every frame pair is off by 0.01 m.
    n, hz = 91, 30.0
    stamps = np.arange(n) / hz
    gt = Trajectory(stamps, np.stack([make_T(np.eye(3), [0.10 * i, 0, 0]) for i in range(n)]))
    est = Trajectory(stamps, np.stack([make_T(np.eye(3), [0.11 * i, 0, 0]) for i in range(n)]))
    r1 = rpe(est, gt, 1, "f")
    assert r1.n_pairs == n - 1
    assert r1.trans.rmse == pytest.approx(0.01, abs=1e-12)
    assert r1.trans.std == pytest.approx(0.0, abs=1e-12)
    assert r1.rot_deg.max == pytest.approx(0.0, abs=1e-9)
    r10 = rpe(est, gt, 10, "f")
    assert r10.n_pairs == 9  # consecutive, non-overlapping pairs (0, 10), ..., (80, 90)
    assert r10.trans.mean == pytest.approx(0.1, abs=1e-12)
    rs = rpe(est, gt, 1.0, "s")  # 1 s = 30 frames
    np.testing.assert_array_equal(rs.pairs[:, 1] - rs.pairs[:, 0], 30)
    assert rs.n_pairs == n - 31  # the pair ending on the last pose is dropped (TUM rule)
    assert rs.trans.median == pytest.approx(0.3, abs=1e-12)


def test_constant_body_frame_offset_general_motion() -> None:
    # est's relative motion = gt's relative motion followed by a fixed body-frame step D.
    gt = _smooth_gt()
    D = se3_exp([0.003, -0.004, 0.0, 0.0, 0.0, 0.0])  # |t| = 5 mm, no rotation
    est_poses = [gt.T_world_cam[0]]
    for k in range(1, len(gt)):
        rel = np.linalg.inv(gt.T_world_cam[k - 1]) @ gt.T_world_cam[k]
        est_poses.append(est_poses[-1] @ rel @ D)
    est = _with_poses(gt, np.stack(est_poses))
    r = rpe(est, gt)
    np.testing.assert_allclose(r.trans_errors_m, 0.005, atol=1e-9)
    assert r.rot_deg.max < 1e-5


def test_association_is_used_and_too_few_matches_raise() -> None:
    gt = _smooth_gt()
    # Estimate at every other frame, shifted by 5 ms: still associates.
    est = Trajectory(gt.timestamps_s[::2] + 0.005, gt.T_world_cam[::2])
    a = ate(est, gt)
    assert a.stats.n == len(est) and a.stats.rmse < 1e-9
    np.testing.assert_array_equal(a.gt_indices, np.arange(0, len(gt), 2))
    far = Trajectory(gt.timestamps_s + 10.0, gt.T_world_cam)
    with pytest.raises(TrajectoryError, match="associate"):
        ate(far, gt)
    with pytest.raises(TrajectoryError, match="associate"):
        rpe(far, gt)
    two = Trajectory(gt.timestamps_s[:2], gt.T_world_cam[:2])
    with pytest.raises(TrajectoryError, match="at least 3"):
        ate(two, gt, align="se3")
    assert ate(two, gt, align="none").stats.n == 2
    with pytest.raises(TrajectoryError, match="no pose pair"):
        rpe(two, gt, 1.0, "s")


def test_align_umeyama_recovers_similarity() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    R_true, t_true, s_true = so3_exp([0.4, 1.1, -0.7]), np.array([0.3, -1.0, 2.0]), 1.7
    dst = s_true * src @ R_true.T + t_true
    R, t, s = align_umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-12)
    assert s == pytest.approx(s_true, rel=1e-12)
    R, t, s = align_umeyama(src, dst / s_true, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        align_umeyama(src[:, :2], dst[:, :2], with_scale=False)
    with pytest.raises(ValueError, match="shape"):
        align_umeyama(src, dst[:10], with_scale=False)
    with pytest.raises(ValueError, match="degenerate"):
        align_umeyama(np.zeros((5, 3)), dst[:5], with_scale=False)


def test_stats_and_bad_arguments() -> None:
    s = Stats.from_errors(np.array([3.0, 4.0]))
    assert s.rmse == pytest.approx(np.sqrt(12.5))
    assert (s.mean, s.median, s.std, s.min, s.max, s.n) == (3.5, 3.5, 0.5, 3.0, 4.0, 2)
    with pytest.raises(ValueError):
        Stats.from_errors(np.array([]))
    gt = _smooth_gt()
    with pytest.raises(ValueError):
        ate(gt, gt, align="bogus")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        rpe(gt, gt, 1.5, "f")
    with pytest.raises(ValueError):
        rpe(gt, gt, 1, "m")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        rpe_pairs(gt.timestamps_s, 0, "s")


def test_evaluate_and_table() -> None:
    gt = _smooth_gt()
    rng = np.random.default_rng(1)
    noisy = gt.T_world_cam.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.01, size=(len(gt), 3))
    est = _with_poses(gt, noisy)
    res = evaluate(est, gt)
    json.dumps(res)
    assert set(res) >= {"ate", "rpe_per_frame", "rpe_per_second", "n_matched"}
    assert "rpe" not in res
    assert res["n_matched"] == len(gt)
    assert res["rpe_per_frame"]["delta_unit"] == "f" and res["rpe_per_second"]["delta_unit"] == "s"
    assert res["ate"]["rmse"] == pytest.approx(ate(est, gt).stats.rmse)
    res10 = evaluate(est, gt, align="sim3", delta=10, delta_unit="f")
    json.dumps(res10)
    assert res10["rpe"]["delta"] == 10 and res10["rpe"]["n_pairs"] == rpe(est, gt, 10).n_pairs
    assert res10["ate"]["align"] == "sim3"

    short = Trajectory(gt.timestamps_s[:20], gt.T_world_cam[:20])  # < 1 s long
    res_short = evaluate(short, gt)
    assert res_short["rpe_per_second"] is None

    table = format_metrics_table({"raw": res, "optimized": evaluate(gt, gt), "short": res_short})
    lines = table.splitlines()
    assert lines[0] == "| metric | raw | optimized | short |"
    assert len(lines) == 2 + 3 + 2 * 6
    assert any(line.startswith("| ATE rmse (m) |") for line in lines)
    assert any(line.startswith("| RPE rot median (deg, per second) |") and "n/a" in line for line in lines)
    assert f"{res['ate']['rmse']:.4f}" in table


# --------------------------------------------------------------------------------------------------
# Cross-check against evo on real ground truth
# --------------------------------------------------------------------------------------------------


def _perturb(gt: Trajectory, keep: np.ndarray, stamps: np.ndarray, seed: int, scale: float) -> Trajectory:
    """Deterministic random-walk noise on the poses ``gt[keep]``, new timestamps, world change, scale."""
    rng = np.random.default_rng(seed)
    n = keep.size
    dp = np.cumsum(rng.normal(scale=0.002, size=(n, 3)), axis=0)  # ~2 mm / frame random walk
    dw = np.cumsum(rng.normal(scale=np.radians(0.15), size=(n, 3)), axis=0)  # ~0.15 deg / frame
    poses = gt.T_world_cam[keep].copy()
    for k in range(n):
        poses[k, :3, :3] = poses[k, :3, :3] @ so3_exp(dw[k])
        poses[k, :3, 3] = scale * poses[k, :3, 3] + dp[k]
    return Trajectory(stamps, G_WORLD @ poses)


def _tum_find_closest_index(values: np.ndarray, t: float) -> int:
    """Transcription of ``find_closest_index`` of the TUM benchmark's ``evaluate_rpe.py``."""
    beginning, end = 0, len(values)
    difference, best = abs(values[0] - t), 0
    while beginning < end:
        middle = (end + beginning) // 2
        if abs(values[middle] - t) < difference:
            difference, best = abs(values[middle] - t), middle
        if t == values[middle]:
            return middle
        if values[middle] > t:
            end = middle
        else:
            beginning = middle + 1
    return best


def _compare_with_evo(gt_path: Path, est: Trajectory, tmp_path: Path) -> int:
    """Compare ATE/RPE with evo; returns the number of associated poses."""
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core import lie_algebra, sync
    from evo.tools import file_interface

    est_path = tmp_path / "est.txt"
    write_tum(est_path, est, header="perturbed copy of the ground truth")
    gt = read_tum(gt_path)
    est = read_tum(est_path)
    gt_e = file_interface.read_tum_trajectory_file(str(gt_path))
    est_e = file_interface.read_tum_trajectory_file(str(est_path))
    ref_e, est_e = sync.associate_trajectories(gt_e, est_e, max_diff=0.02)

    a_se3 = ate(est, gt, align="se3")
    # Same association as evo's.
    np.testing.assert_array_equal(gt.timestamps_s[a_se3.gt_indices], ref_e.timestamps)
    np.testing.assert_array_equal(est.timestamps_s[a_se3.est_indices], est_e.timestamps)

    def check(ours: Stats, metric: object) -> None:
        for name in ("rmse", "mean", "median", "std", "min", "max"):
            theirs = metric.get_statistic(getattr(evo_metrics.StatisticsType, name))  # type: ignore[attr-defined]
            assert abs(getattr(ours, name) - theirs) <= TOL, (name, getattr(ours, name), theirs)

    for align, correct_scale in (("se3", False), ("sim3", True)):
        est_aligned = copy.deepcopy(est_e)
        _, _, s = est_aligned.align(ref_e, correct_scale=correct_scale)
        ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        ape.process_data((ref_e, est_aligned))
        ours = ate(est, gt, align=align)
        assert abs(ours.scale - s) <= TOL
        check(ours.stats, ape)

    rel_t = evo_metrics.PoseRelation.translation_part
    rel_r = evo_metrics.PoseRelation.rotation_angle_deg
    for delta in (1, 10):
        ours_r = rpe(est, gt, delta, "f")
        for relation, stats in ((rel_t, ours_r.trans), (rel_r, ours_r.rot_deg)):
            m = evo_metrics.RPE(relation, delta, evo_metrics.Unit.frames, all_pairs=False)
            m.process_data((ref_e, est_e))
            assert m.error.size == ours_r.n_pairs
            check(stats, m)

    # Per second: evo 1.38 has no time delta for RPE (Unit.seconds is rejected), so the pairs come from
    # a transcription of TUM's evaluate_rpe.py --fixed_delta and the errors from evo's own RPE code.
    ours_s = rpe(est, gt, 1.0, "s")
    stamps = est_e.timestamps
    pairs = []
    for i in range(len(stamps)):
        j = _tum_find_closest_index(stamps, stamps[i] + 1.0)
        if j != len(stamps) - 1:
            pairs.append((i, j))
    np.testing.assert_array_equal(ours_s.pairs, np.array(pairs))
    Q, P = ref_e.poses_se3, est_e.poses_se3
    E = [evo_metrics.RPE.rpe_base(Q[i], Q[j], P[i], P[j]) for i, j in pairs]
    t_err = np.array([np.linalg.norm(e[:3, 3]) for e in E])
    r_err = np.array([lie_algebra.so3_log_angle(e[:3, :3], degrees=True) for e in E])
    for ours_stats, errs in ((ours_s.trans, t_err), (ours_s.rot_deg, r_err)):
        theirs = Stats.from_errors(errs)
        for name in ("rmse", "mean", "median"):
            assert abs(getattr(ours_stats, name) - getattr(theirs, name)) <= TOL
    return a_se3.stats.n


@pytest.mark.needs_data("7scenes_seq_a/groundtruth.txt")
def test_cross_check_evo_7scenes(shared_data: Path, tmp_path: Path) -> None:
    gt_path = shared_data / "7scenes_seq_a" / "groundtruth.txt"
    gt = read_tum(gt_path)
    keep = np.array([k for k in range(len(gt)) if k % 7 != 3])  # drop every 7th frame
    stamps = gt.timestamps_s[keep] + 0.004  # shifted clock, within the 0.02 s window
    est = _perturb(gt, keep, stamps, seed=7, scale=1.2)
    assert _compare_with_evo(gt_path, est, tmp_path) == keep.size


@pytest.mark.needs_data("tum_fr1_xyz_index/groundtruth.txt", "tum_fr1_xyz_index/rgb.txt")
def test_cross_check_evo_tum_fr1_xyz(shared_data: Path, tmp_path: Path) -> None:
    root = shared_data / "tum_fr1_xyz_index"
    gt_path, rgb_path = root / "groundtruth.txt", root / "rgb.txt"
    gt = read_tum(gt_path)
    rgb_stamps = np.array([float(line.split()[0]) for line in rgb_path.read_text().splitlines() if line and line[0] != "#"])
    # Estimate at the camera timestamps (~30 Hz) against the 100 Hz ground truth: the pose of the gt
    # sample nearest in time, perturbed; association has to pick the right gt sample.
    nearest = np.array([int(np.argmin(np.abs(gt.timestamps_s - t))) for t in rgb_stamps])
    est = _perturb(gt, nearest, rgb_stamps, seed=11, scale=0.9)
    n_matched = _compare_with_evo(gt_path, est, tmp_path)
    assert 0.9 * len(est) < n_matched < len(est)  # a few camera frames have no gt within 0.02 s


@pytest.mark.parametrize("n", [80, 4200])  # (4200: the pairs go in several blocks)
def test_rpe_matches_the_4x4_definition_on_random_trajectories(n: int) -> None:
    """`rpe` works on rotation/translation blocks; it must equal ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` computed
    with full 4x4 inverses, for frame and time deltas and an estimate sampled at other timestamps."""
    rng = np.random.default_rng(7)
    ts = 100.0 + np.arange(n) / 30.0

    def walk(scale: float) -> np.ndarray:
        T = [np.eye(4)]
        for _ in range(n - 1):
            T.append(T[-1] @ se3_exp(rng.normal(0, scale, 6)))
        return np.stack(T)

    gt = Trajectory(ts, walk(0.05))
    est = Trajectory(ts[::2] + 0.001, walk(0.08)[::2])  # every other frame, 1 ms off
    for delta, unit in ((1, "f"), (3, "f"), (0.2, "s")):
        r = rpe(est, gt, delta, unit)
        idx_gt = np.searchsorted(gt.timestamps_s, est.timestamps_s - 0.001)
        t_ref, r_ref = [], []
        for a, b in r.pairs:
            P_rel = np.linalg.inv(est.T_world_cam[a]) @ est.T_world_cam[b]
            Q_rel = np.linalg.inv(gt.T_world_cam[idx_gt[a]]) @ gt.T_world_cam[idx_gt[b]]
            E = np.linalg.inv(Q_rel) @ P_rel
            t_ref.append(np.linalg.norm(E[:3, 3]))
            r_ref.append(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
        assert r.n_pairs > 5
        np.testing.assert_allclose(r.trans_errors_m, t_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(r.rot_errors_deg, r_ref, rtol=1e-7, atol=1e-7)
