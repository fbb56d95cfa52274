"""Covariance calibration: known over- and under-confidence recovered, shared error discounted, a biased model
factor kept from making the graph worse than the chain."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.graph_config import PoseGraphConfig
from cemslam.backend.pose_graph import PoseGraph
from cemslam.config import GatingConfig
from cemslam.geometry.lie import se3_exp, se3_inv, se3_log
from cemslam.slam.consistency import ChainGate
from cemslam.slam.covariance_calibration import (
    CHI2_6_MEDIAN,
    FactorCalibration,
    disagreement_ratio,
    independent_scale,
)


def _records(n: int, true_over_claimed: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` independent factors claiming covariance ``C`` whose errors have ``true_over_claimed * C``; the chain's
    ``S`` is right and of the same size (so both terms matter)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, 6, 6)) * 1e-3
    C = A @ A.transpose(0, 2, 1) + 1e-6 * np.eye(6)
    S = np.broadcast_to(np.diag([4e-6] * 3 + [1e-6] * 3), (n, 6, 6)).copy()
    e_chain = np.einsum("nij,nj->ni", np.linalg.cholesky(S), rng.normal(size=(n, 6)))
    e_factor = np.einsum("nij,nj->ni", np.linalg.cholesky(true_over_claimed * C), rng.normal(size=(n, 6)))
    return e_factor - e_chain, S, C


@pytest.mark.parametrize("truth", [2.0, 0.5])
def test_independent_scale_recovers_over_and_under_confidence(truth: float) -> None:
    d, S, C = _records(400, truth, seed=3)
    # The median of 400 chi-square(6) draws scatters by ~ +-5 %; 20 % is the bar.
    assert independent_scale(d, S, C, 0.01, 100.0) == pytest.approx(truth, rel=0.2)
    assert independent_scale(d, S, C, 1.0, 100.0) == (pytest.approx(truth, rel=0.2) if truth > 1 else 1.0)


def test_right_covariances_give_ratio_one() -> None:
    d, S, C = _records(400, 1.0, seed=4)
    assert disagreement_ratio(d, S, C) == pytest.approx(1.0, rel=0.15)


def test_over_confident_factors_are_scaled_up() -> None:
    """An over-confident kind (2x) gets its covariance doubled, within 20 %."""
    d, S, C = _records(200, 2.0, seed=5)
    cal = FactorCalibration(window=200, min_factors=5)
    for k in range(200):
        cal.observe("model", d[k], S[k], C[k])
    assert cal.scale("model") == pytest.approx(2.0, rel=0.2)
    assert cal.report()["model"]["n"] == 200


def _shared(n: int, independent_share: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Factors whose error is the chain's own plus an independent part: ``(e_chain, e_factor, S, C)``, both
    covariances right (``S = C``), the disagreement ``independent_share`` of what independence would give."""
    rng = np.random.default_rng(seed)
    S = np.eye(6) * 1e-6
    e_chain = 1e-3 * rng.normal(size=(n, 6))
    # e_factor = a e_chain + b w with a^2 + b^2 = 1 (so Cov(e_factor) = C) and (1 - a)^2 + b^2 = 2 share.
    a = 1.0 - independent_share
    b = np.sqrt(1.0 - a * a)
    e_factor = a * e_chain + b * 1e-3 * rng.normal(size=(n, 6))
    return e_chain, e_factor, np.broadcast_to(S, (n, 6, 6)), np.broadcast_to(S, (n, 6, 6))


def test_shared_error_is_discounted_so_the_fusion_is_not_over_confident() -> None:
    """A factor that repeats the chain's error agrees with it too well; entered with its covariance over the share
    of new information, the fusion of the two (as independent factors) claims about the error it has, where the
    factor's own covariance would claim twice the certainty."""
    e_chain, e_factor, S, C = _shared(400, 0.1, seed=6)
    cal = FactorCalibration(window=400, min_factors=5)
    for k in range(400):
        cal.observe("keyframe", e_factor[k] - e_chain[k], S[k], C[k])
    r = cal.report()["keyframe"]["ratio"]
    assert r == pytest.approx(0.1, rel=0.2)
    assert cal.scale("keyframe") == pytest.approx(1.0 / r)

    def fused_nees(scale: float) -> float:
        # Two measurements (chain error e_c with S, factor error e_f with scale * C) fused as independent.
        info_c, info_f = np.linalg.inv(S[0]), np.linalg.inv(scale * C[0])
        P = np.linalg.inv(info_c + info_f)
        e = (P @ (info_c @ e_chain.T + info_f @ e_factor.T)).T
        return float(np.median(np.einsum("ni,ij,nj->n", e, np.linalg.inv(P), e)))

    assert fused_nees(1.0) > 1.7 * CHI2_6_MEDIAN  # its own covariance: ~2x over-confident
    assert fused_nees(cal.scale("keyframe")) == pytest.approx(CHI2_6_MEDIAN, rel=0.2)


def test_a_kind_without_its_own_factors_borrows_the_pooled_scale() -> None:
    d, S, C = _records(30, 4.0, seed=8)
    cal = FactorCalibration(window=50, min_factors=5)
    assert cal.scale("model") == 1.0
    for k in range(3):
        cal.observe("model", d[k], S[k], C[k])
    assert cal.scale("model") == 1.0  # 3 records in all: nothing yet
    for k in range(3, 30):
        cal.observe("keyframe", d[k], S[k], C[k])
    # The pooled 30 records (of which the keyframes hold 27 and scale on their own).
    assert cal.scale("model") == pytest.approx(cal.scale("keyframe"), rel=0.1) and cal.scale("model") > 2.0
    assert cal.report()["model"]["ratio"] is None


def test_bounds_and_bad_input() -> None:
    d, S, C = _records(50, 1e4, seed=9)
    cal = FactorCalibration(window=50, min_factors=5, max_scale=8.0)
    for k in range(50):
        cal.observe("model", d[k], S[k], C[k])
    assert cal.scale("model") == 8.0
    with pytest.raises(ValueError, match="d \\(6,\\)"):
        cal.observe("model", np.zeros(3), S[0], C[0])
    with pytest.raises(ValueError, match="max_scale"):
        FactorCalibration(max_scale=0.5)
    cal.observe("model", np.full(6, np.nan), S[0], C[0])  # not comparable: ignored
    assert cal.report()["model"]["n"] == 50


def _rpe(T_world_cam: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """Per-frame RPE RMSE: translation (m), rotation (rad)."""
    errs = np.array([se3_log(se3_inv(se3_inv(T_world_cam[k]) @ T_world_cam[k + 1])
                             @ se3_inv(T_gt[k]) @ T_gt[k + 1]) for k in range(len(T_gt) - 1)])
    return float(np.sqrt(np.mean(np.sum(errs[:, :3] ** 2, 1)))), float(np.sqrt(np.mean(np.sum(errs[:, 3:] ** 2, 1))))


def _biased_model_run(calibrate: bool) -> tuple[tuple[float, float], tuple[float, float]]:
    """A chain of 120 noisy frame edges (right covariances) and, every 6 frames, a model factor between keyframes
    that repeats the chain's error over its span (as the model fused at the chain's poses does) while claiming a
    quarter of the chain's covariance; four of them are 1 degree off in rotation (within the gate's reach).
    Returns the per-frame RPE (m, rad) of the chain and of the optimum."""
    rng = np.random.default_rng(12)
    n, every = 120, 6
    sig = np.array([1e-3] * 3 + [2e-3] * 3)
    cov = np.diag(sig**2)
    step = se3_exp(np.array([0.01, 0.0, 0.002, 0.0, 0.01, 0.0]))
    T_gt = [np.eye(4)]
    T_raw = [np.eye(4)]
    meas = []
    for _ in range(n - 1):
        T_gt.append(T_gt[-1] @ step)
        m = step @ se3_exp(sig * rng.normal(size=6))
        meas.append(m)
        T_raw.append(T_raw[-1] @ m)
    gate = ChainGate(GatingConfig(calibrate=calibrate))
    graph = PoseGraph(PoseGraphConfig(marginalize_frames=False, incremental=False))
    for k in range(n):
        graph.add_pose(k, T_raw[k])
    graph.add_prior(0, np.eye(4))
    bias = se3_exp(np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.radians(1.0)]))
    biased = {24, 48, 72, 96}
    last = 0
    for k in range(1, n):
        gate.advance(meas[k - 1], cov)
        graph.add_between(k - 1, k, meas[k - 1], cov)
        if k % every == 0:
            gate.keep(k)
            T_chain, S = gate.chain(last, k)
            T_model = T_chain @ se3_exp(0.3 * sig * rng.normal(size=6)) @ (bias if k in biased else np.eye(4))
            out = gate.admit("model", last, k, T_model, 0.25 * S)
            if out is not None:
                graph.add_between(last, k, T_model, out, kind="model")
            last = k
    est = graph.optimize()
    T_opt = np.array([est[k] for k in range(n)])
    return _rpe(np.array(T_raw), np.array(T_gt)), _rpe(T_opt, np.array(T_gt))


def test_a_biased_model_factor_does_not_make_the_graph_worse_than_the_chain() -> None:
    raw, opt = _biased_model_run(calibrate=True)
    assert opt[0] <= 1.02 * raw[0] and opt[1] <= 1.02 * raw[1]
    raw_off, opt_off = _biased_model_run(calibrate=False)
    assert raw_off == raw
    # Measured: rotation RPE x1.011 calibrated, x1.062 with the factors' own covariances.
    assert opt_off[1] > 1.04 * raw_off[1]
