"""benchmarks/gt_jitter.py: the floor a noisy ground truth puts under the per-frame rotation RPE."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from cemslam.geometry.lie import so3_exp, so3_log


def _module():  # (the benchmarks are scripts, not a package)
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "gt_jitter.py"
    spec = importlib.util.spec_from_file_location("gt_jitter", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _smooth(n: int) -> np.ndarray:
    """(n, 4, 4) a camera turning and moving smoothly, 0.3 deg and 2 mm per frame."""
    t = np.arange(n) / 30.0
    T = np.tile(np.eye(4), (n, 1, 1))
    for i, ti in enumerate(t):
        T[i, :3, :3] = so3_exp(np.radians(9.0) * np.array([np.sin(ti), ti, 0.3 * np.cos(0.5 * ti)]))
        T[i, :3, 3] = 0.06 * np.array([ti, np.sin(ti), 0.0])
    return T


def test_the_floor_of_white_ground_truth_noise_is_its_own_rpe() -> None:
    gj = _module()
    n, sigma_axis_deg = 2000, 0.05
    truth = _smooth(n)
    rng = np.random.default_rng(0)
    noisy = truth.copy()
    for i in range(n):
        noisy[i, :3, :3] = truth[i, :3, :3] @ so3_exp(np.radians(rng.normal(0.0, sigma_axis_deg, 3)))
    ok = np.ones(n, bool)
    # The RPE of the exact trajectory against the noisy ground truth: what the noise alone accounts for.
    rel_err = [so3_log((np.linalg.inv(noisy[i]) @ noisy[i + 1])[:3, :3].T @ (np.linalg.inv(truth[i]) @ truth[i + 1])[:3, :3])
               for i in range(n - 1)]
    rpe_deg = float(np.degrees(np.sqrt(np.mean(np.sum(np.square(rel_err), axis=1)))))
    g = gj.rms(gj.second_differences(noisy, ok)[2])
    e = gj.rms(gj.second_differences(truth, ok)[2])
    low, high = gj.floor_range(g, e)
    assert abs(low - rpe_deg) < 0.05 * rpe_deg, (low, rpe_deg)
    assert high >= low
    # Without noise the ground truth accounts for nothing.
    assert gj.floor_range(e, e)[0] == 0.0


def test_a_missing_pose_breaks_its_pairs_and_triples() -> None:
    gj = _module()
    T = _smooth(10)
    ok = np.ones(10, bool)
    ok[4] = False
    rot, trans, d2r, d2t = gj.second_differences(T, ok)
    assert rot.shape == (7, 3) and trans.shape == (7, 3)  # pairs 3-4 and 4-5 gone
    assert d2r.shape == (5, 3) and d2t.shape == (5, 3)  # triples 2-4, 3-5, 4-6 gone
