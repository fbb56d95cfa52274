"""The consistency gate: chi-square quantiles, the chain's propagated covariance, and what it rejects."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cemslam.config import GatingConfig
from cemslam.geometry.lie import adjoint, se3_exp, se3_inv, se3_log
from cemslam.slam.consistency import ChainGate, chi2_6_quantile


def _cdf6(x: float) -> float:
    h = 0.5 * x
    return 1.0 - math.exp(-h) * (1.0 + h + 0.5 * h * h)


def test_chi2_quantiles() -> None:
    assert chi2_6_quantile(0.5) == pytest.approx(5.348, abs=1e-3)  # tabulated values
    assert chi2_6_quantile(0.999) == pytest.approx(22.458, abs=1e-3)
    for p in (0.01, 0.9, 0.99999):
        assert _cdf6(chi2_6_quantile(p)) == pytest.approx(p, abs=1e-12)
    with pytest.raises(ValueError, match="probability"):
        chi2_6_quantile(1.0)


def _motions(n: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    Ts = [se3_exp(np.r_[0.05 * rng.normal(size=3), 0.05 * rng.normal(size=3)]) for _ in range(n)]
    covs = []
    for _ in range(n):
        A = rng.normal(size=(6, 6)) * 1e-3
        covs.append(A @ A.T + 1e-6 * np.eye(6))
    return Ts, covs


def test_chain_covariance_is_first_order_propagation() -> None:
    """Between any two kept frames: the product of the motions, and the covariance propagated one motion at a time
    (``S <- Ad(T_m^-1) S Ad(T_m^-1)^T + C_m`` for ``T_i_j = T_i_j @ T_m``)."""
    Ts, covs = _motions(8, seed=1)
    gate = ChainGate(GatingConfig())
    for k, (T, C) in enumerate(zip(Ts, covs, strict=True), start=1):
        gate.advance(T, C)
        if k in (3, 5):
            gate.keep(k)
    for i, j in [(0, 3), (3, 5), (3, 8), (0, 8), (5, 8)]:
        T_ref, S_ref = np.eye(4), np.zeros((6, 6))
        for m in range(i, j):
            A = adjoint(se3_inv(Ts[m]))
            S_ref = A @ S_ref @ A.T + covs[m]
            T_ref = T_ref @ Ts[m]
        T_i_j, S = gate.chain(i, j)
        np.testing.assert_allclose(T_i_j, T_ref, atol=1e-12)
        np.testing.assert_allclose(S, S_ref, rtol=1e-9, atol=1e-15)
    assert gate.chain(4, 8) is None  # frame 4 was not kept
    assert gate.chain(5, 3) is None


def test_chain_covariance_matches_sampling() -> None:
    """The propagated covariance is what perturbing each motion gives (small noise: first order holds)."""
    Ts, covs = _motions(5, seed=2)
    gate = ChainGate(GatingConfig())
    for T, C in zip(Ts, covs, strict=True):
        gate.advance(T, C)
    T_chain, S = gate.chain(0, 5)
    rng = np.random.default_rng(3)
    Ls = [np.linalg.cholesky(C) for C in covs]
    samples = []
    for _ in range(2000):
        T = np.eye(4)
        for Tm, L in zip(Ts, Ls, strict=True):
            T = T @ Tm @ se3_exp(L @ rng.normal(size=6))
        samples.append(se3_log(se3_inv(T_chain) @ T))
    emp = np.cov(np.array(samples).T)
    sd = np.sqrt(np.diag(S))
    # Sampling error of a covariance entry from 2000 draws: ~ sqrt(2/2000) = 3 % of the scale; 10 % leaves margin.
    np.testing.assert_allclose(emp / np.outer(sd, sd), S / np.outer(sd, sd), atol=0.1)


def test_admit_rejects_what_the_chain_rules_out() -> None:
    cov = np.diag([1e-6] * 3 + [1e-6] * 3)  # 1 mm, 1 mrad per motion
    gate = ChainGate(GatingConfig(kinds=["keyframe", "model", "loop"]))
    for _ in range(4):
        gate.advance(se3_exp(np.array([0.01, 0, 0, 0, 0, 0])), cov)
    gate.keep(4)
    T_chain, S = gate.chain(0, 4)
    good = T_chain @ se3_exp(np.array([0.002, 0, 0, 0, 0, 0]))  # 2 mm off: within 4 motions of 1 mm
    bad = T_chain @ se3_exp(np.array([0.02, 0, 0, 0, 0, 0]))  # 2 cm off
    assert gate.nees(0, 4, T_chain, cov) == pytest.approx(0.0, abs=1e-12)
    assert gate.nees(0, 4, good, cov) == pytest.approx(0.002**2 / (S[0, 0] + 1e-6), rel=1e-6)
    assert np.array_equal(gate.admit("model", 0, 4, good, cov), cov)
    assert gate.admit("model", 0, 4, bad, cov) is None
    assert np.array_equal(gate.admit("odometry", 0, 4, bad, cov), cov)  # not a gated kind
    assert np.array_equal(gate.admit("loop", 2, 4, bad, cov), cov)  # frame 2 unknown: nothing to test against
    r = gate.report()
    assert r["checked"] == {"model": 2} and r["rejected"] == {"model": 1}
    assert r["max_nees"] == pytest.approx(chi2_6_quantile(0.999))

    off = ChainGate(GatingConfig(enabled=False))
    off.advance(np.eye(4), cov)
    assert np.array_equal(off.admit("model", 0, 1, bad, cov), cov) and off.report()["checked"] == {}
    only_loops = ChainGate(GatingConfig(kinds=["loop"]))
    only_loops.advance(np.eye(4), cov)
    assert np.array_equal(only_loops.admit("model", 0, 1, bad, cov), cov)
    assert only_loops.admit("loop", 0, 1, bad, cov) is None


def _gate_with_chain(n: int, sigma: float, config: GatingConfig) -> ChainGate:
    gate = ChainGate(config)
    for k in range(1, n + 1):
        gate.advance(se3_exp(np.array([0.01, 0, 0, 0, 0, 0])), np.eye(6) * sigma**2)
        gate.keep(k)
    return gate


def test_calibration_scales_factors_to_their_disagreement() -> None:
    """Factors that scatter about the chain 4x more than they claim get covariances ~16x theirs (once calibrated);
    factors that agree with it better than their covariances allow are divided by that share (never smaller);
    the scale is capped."""
    rng = np.random.default_rng(7)
    chain_sigma, claimed, true = 1e-4, 1e-3, 4e-3  # the chain is far more certain than the factors
    cov = np.eye(6) * claimed**2
    gate = _gate_with_chain(240, chain_sigma, GatingConfig(probability=0.999999))
    scales = []
    for k in range(120):
        T_chain, _ = gate.chain(2 * k, 2 * k + 1)
        T = T_chain @ se3_exp(true * rng.normal(size=6))
        out = gate.admit("model", 2 * k, 2 * k + 1, T, cov)
        scales.append(gate.scale("model"))
        assert out is None or np.allclose(out, cov * scales[-2 if k else -1]) or k < 5
    assert scales[0] == 1.0  # not calibrated before calibration_min_factors
    # s ~ (4e-3 / 1e-3)^2 = 16 (the chain adds 1 %); the median of 50 draws scatters ~ +-25 %.
    assert 10 < np.median(scales[60:]) < 24
    assert gate.report()["scale"]["model"] == scales[-1]

    agree = _gate_with_chain(40, chain_sigma, GatingConfig())
    for k in range(20):
        T_chain, _ = agree.chain(k, k + 1)
        agree.admit("model", k, k + 1, T_chain @ se3_exp(0.3 * claimed * rng.normal(size=6)), cov)
    # The disagreement is 0.3^2 = 9 % of what the covariances allow: the factors enter with ~1 / 0.09 = 11x theirs
    # (the median of 20 draws scatters by ~ +-35 %).
    assert 6 < agree.scale("model") < 20
    off = _gate_with_chain(40, chain_sigma, GatingConfig(calibrate=False))
    for k in range(20):
        T_chain, _ = off.chain(k, k + 1)
        assert np.array_equal(off.admit("model", k, k + 1, T_chain @ se3_exp(0.3 * claimed * rng.normal(size=6)), cov),
                              cov)
    assert off.scale("model") == 1.0 and off.report()["calibration"] == {}

    capped = _gate_with_chain(40, chain_sigma, GatingConfig(max_scale=4.0, probability=0.999999))
    for k in range(20):
        T_chain, _ = capped.chain(k, k + 1)
        capped.admit("model", k, k + 1, T_chain @ se3_exp(true * rng.normal(size=6)), cov)
    assert capped.scale("model") == 4.0


def test_a_long_chain_reads_old_keyframes_back_exactly() -> None:
    """Past the first chunks of kept states (they wait in a temporary file), the chain between two kept frames is
    exactly what the products and sums kept in memory give; frames kept twice or never are handled."""
    Ts, covs = _motions(1200, seed=4)
    gate = ChainGate(GatingConfig())
    gate.keep(0)  # (frame 0 is kept from the start: keeping it again changes nothing)
    T_world, S_world, ref = np.eye(4), np.zeros((6, 6)), {0: (np.eye(4), np.zeros((6, 6)))}
    for k, (T, C) in enumerate(zip(Ts, covs, strict=True), start=1):
        gate.advance(T, C)
        T_world = T_world @ T
        A = adjoint(T_world)
        S_world = S_world + A @ C @ A.T
        if k % 2 == 0:
            gate.keep(k)
            ref[k] = (T_world.copy(), S_world.copy())
    assert gate._kept.in_memory < len(gate._kept) // 256  # most of the kept states are not in memory
    for i, j in [(0, 2), (2, 1200), (600, 1198), (0, 1200), (1000, 1100)]:
        (T_i, S_i), (T_j, S_j) = ref[i], ref[j]
        A = adjoint(se3_inv(T_j))
        T_i_j, S = gate.chain(i, j)
        np.testing.assert_array_equal(T_i_j, se3_inv(T_i) @ T_j)
        np.testing.assert_array_equal(S, A @ (S_j - S_i) @ A.T)
    assert gate.chain(3, 1200) is None and gate.chain(0, 1201) is None


def test_keep_only_the_latest_frame() -> None:
    gate = ChainGate(GatingConfig())
    gate.advance(np.eye(4), np.eye(6))
    with pytest.raises(ValueError, match="latest frame 1"):
        gate.keep(0)


def test_config_rejects_unknown_kinds() -> None:
    with pytest.raises(ValueError, match="gating.kinds"):
        GatingConfig(kinds=["odometry"])
    with pytest.raises(ValueError, match="gating.probability"):
        GatingConfig(probability=1.5)


def test_loops_keep_their_own_covariance() -> None:
    """Keyframe and model factors are calibrated; a loop, whose long stretch of chain is no reference, is not."""
    rng = np.random.default_rng(3)
    cov = np.eye(6) * 1e-6
    gate = _gate_with_chain(60, 1e-4, GatingConfig(kinds=["keyframe", "model", "loop"], probability=0.999999))
    for k in range(30):
        T_chain, _ = gate.chain(k, k + 1)
        gate.admit("model", k, k + 1, T_chain @ se3_exp(0.1e-3 * rng.normal(size=6)), cov)
        gate.admit("loop", k, k + 30, gate.chain(k, k + 30)[0] @ se3_exp(0.1e-3 * rng.normal(size=6)), cov)
    assert gate.scale("model") > 10.0
    assert gate.scale("loop") == 1.0 and "loop" not in gate.report()["calibration"]
    T_chain, _ = gate.chain(40, 59)
    assert np.array_equal(gate.admit("loop", 40, 59, T_chain, cov), cov)
