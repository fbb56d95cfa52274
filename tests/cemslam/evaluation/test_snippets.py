"""Tests for cemslam.evaluation.snippets: the snippet ATE against a brute-force transcription and known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cemslam.errors import TrajectoryError
from cemslam.evaluation.snippets import snippet_ate
from cemslam.geometry.lie import make_T, se3_exp, so3_exp
from cemslam.geometry.trajectory import Trajectory


def _walk(n: int, seed: int, step: float = 0.3) -> Trajectory:
    """A random 3-D walk at 10 Hz (general rotations and translations)."""
    rng = np.random.default_rng(seed)
    T = [make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))]
    for _ in range(n - 1):
        T.append(T[-1] @ se3_exp(np.concatenate([rng.normal(0, step, 3), rng.normal(0, 0.1, 3)])))
    return Trajectory(np.arange(n) / 10.0, np.stack(T))


def _brute_force(est: Trajectory, gt: Trajectory, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-window (rmse, SfMLearner value), written as SfMLearner's script does it: each snippet made relative to
    its first pose with full 4x4 inverses, positions offset so the first frames coincide, scale by 1-D least
    squares (np.linalg.lstsq), then ``sqrt(sum |e|^2) / n``. Poses are paired by index (same timestamps)."""
    rmse, sfm = [], []
    for i in range(len(gt) - n + 1):
        g = np.array([(np.linalg.inv(gt.T_world_cam[i]) @ gt.T_world_cam[i + k])[:3, 3] for k in range(n)])
        q = np.array([(np.linalg.inv(est.T_world_cam[i]) @ est.T_world_cam[i + k])[:3, 3] for k in range(n)])
        q = q + (g[0] - q[0])
        s = np.linalg.lstsq(q.reshape(-1, 1), g.reshape(-1), rcond=None)[0][0]
        sq = 0.0
        for k in range(n):
            for c in range(3):
                sq += (s * q[k, c] - g[k, c]) ** 2
        rmse.append(math.sqrt(sq / n))
        sfm.append(math.sqrt(sq) / n)
    return np.array(rmse), np.array(sfm)


def test_matches_brute_force_on_a_noisy_walk() -> None:
    gt = _walk(40, seed=1)
    rng = np.random.default_rng(5)
    noisy = np.stack([T @ se3_exp(rng.normal(0, [0.02, 0.02, 0.02, 0.01, 0.01, 0.01])) for T in gt.T_world_cam])
    est = Trajectory(gt.timestamps_s, noisy)
    for n in (2, 3, 5):
        r = snippet_ate(est, gt, n)
        rmse, sfm = _brute_force(est, gt, n)
        assert r.rmse_m.size == len(gt) - n + 1
        np.testing.assert_allclose(r.rmse_m, rmse, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(r.sfmlearner_m, sfm, rtol=1e-9, atol=1e-12)
        d = r.to_dict()
        assert d["n_windows"] == len(gt) - n + 1
        assert d["sfmlearner"]["mean"] == pytest.approx(float(np.mean(sfm)), rel=1e-9)
        assert d["sfmlearner"]["std"] == pytest.approx(float(np.std(sfm)), rel=1e-9)
        assert d["rmse"]["mean"] > 1e-3  # the noise is seen


def test_global_similarity_gives_zero() -> None:
    gt = _walk(30, seed=2)
    G = make_T(so3_exp([0.4, -1.2, 0.3]), [5.0, -3.0, 2.0])
    poses = gt.T_world_cam.copy()
    poses[:, :3, 3] *= 3.7  # a different scale of the whole trajectory
    est = Trajectory(gt.timestamps_s + 0.003, G @ poses)  # another world frame, clock 3 ms off
    r = snippet_ate(est, gt, 5)
    assert r.rmse_m.size == 26
    assert float(np.max(r.rmse_m)) < 1e-9
    np.testing.assert_allclose(r.scales, 1 / 3.7, rtol=1e-9)


def test_known_per_window_rotation_error() -> None:
    """Planar motion along the camera's x axis at 0.5 m/frame; the estimate has the right positions but the
    camera orientation of every even frame is off by theta about z (the plane's normal). A window starting
    at an even frame then sees its snippet rotated by theta: scale cos(theta), errors |g_k| sin(theta), so
    rmse = 0.5 sin(theta) sqrt(mean_k k^2) = 0.5 sin(theta) sqrt(6) for 5 frames; odd windows are exact."""
    n_frames, v, theta = 21, 0.5, np.radians(20.0)
    gt_T = np.stack([make_T(np.eye(3), [v * k, 0.0, 0.0]) for k in range(n_frames)])
    est_T = gt_T.copy()
    est_T[::2, :3, :3] = so3_exp([0.0, 0.0, theta])
    stamps = np.arange(n_frames) / 10.0
    r = snippet_ate(Trajectory(stamps, est_T), Trajectory(stamps, gt_T), 5)
    expected = np.where(np.arange(17) % 2 == 0, v * np.sin(theta) * np.sqrt(6.0), 0.0)
    np.testing.assert_allclose(r.rmse_m, expected, atol=1e-12)
    np.testing.assert_allclose(r.scales[::2], np.cos(theta), atol=1e-12)
    d = r.to_dict()
    e = v * np.sin(theta) * np.sqrt(6.0)
    assert d["rmse"]["mean"] == pytest.approx(e * 9 / 17, rel=1e-12)  # 9 even windows of 17
    assert d["rmse"]["std"] == pytest.approx(e * math.sqrt(9 / 17 * 8 / 17), rel=1e-12)
    assert d["sfmlearner"]["mean"] == pytest.approx(e * 9 / 17 / math.sqrt(5), rel=1e-12)


def test_still_estimate_and_bad_arguments() -> None:
    gt = _walk(8, seed=3)
    still = Trajectory(gt.timestamps_s, np.broadcast_to(np.eye(4), (8, 4, 4)))
    r = snippet_ate(still, gt, 3)
    np.testing.assert_array_equal(r.scales, 0.0)  # nothing to scale: the error is the ground truth's motion
    for i in range(6):
        g = [(np.linalg.inv(gt.T_world_cam[i]) @ gt.T_world_cam[i + k])[:3, 3] for k in range(3)]
        assert r.rmse_m[i] == pytest.approx(math.sqrt(sum(float(x @ x) for x in g) / 3), rel=1e-12)
    with pytest.raises(ValueError, match="at least 2"):
        snippet_ate(gt, gt, 1)
    with pytest.raises(TrajectoryError, match="fewer than the snippet length 9"):
        snippet_ate(gt, gt, 9)
    with pytest.raises(TrajectoryError, match="associate"):
        snippet_ate(Trajectory(gt.timestamps_s + 100.0, gt.T_world_cam), gt, 3)
