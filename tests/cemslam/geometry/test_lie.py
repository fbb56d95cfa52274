"""Tests for cemslam.geometry.lie: exp/log round trips, quaternions, GTSAM ordering and convention."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.geometry.lie import (
    R_to_quat_xyzw,
    adjoint,
    check_pose,
    cov_to_gtsam_order,
    hat,
    make_T,
    quat_xyzw_to_R,
    rotation_angle_deg,
    se3_exp,
    se3_inv,
    se3_log,
    so3_exp,
    so3_log,
    twist_to_gtsam_order,
)

RNG_SEED = 1234


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    """A random unit 3-vector."""
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


def _random_twists(n: int, max_angle: float = 3.0) -> list[np.ndarray]:
    """``n`` random twists ``[v, omega]`` with rotation angle below ``max_angle`` radians."""
    rng = np.random.default_rng(RNG_SEED)
    out = []
    for _ in range(n):
        w = _random_axis(rng) * rng.uniform(0.0, max_angle)
        v = rng.normal(size=3)
        out.append(np.concatenate([v, w]))
    return out


def _is_rotation(R: np.ndarray) -> bool:
    """Orthonormal with determinant +1."""
    return bool(np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0, atol=1e-12))


# --------------------------------------------------------------------------------------------------
# SO(3)


def test_hat_is_cross_product() -> None:
    """hat(w) @ x == w x x."""
    w, x = np.array([0.3, -1.2, 2.0]), np.array([1.5, 0.2, -0.7])
    np.testing.assert_allclose(hat(w) @ x, np.cross(w, x), atol=1e-15)


def test_so3_exp_known_rotation() -> None:
    """90 deg about z maps x to y."""
    R = so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


@pytest.mark.parametrize("xi", _random_twists(30))
def test_so3_round_trip_random(xi: np.ndarray) -> None:
    """so3_log(so3_exp(w)) == w for angles in [0, 3) rad."""
    w = xi[3:]
    R = so3_exp(w)
    assert _is_rotation(R)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-10)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-10, 3e-9, 9e-9])
def test_so3_round_trip_small_angle(angle: float) -> None:
    """Small-angle branch (< 1e-8) keeps full relative precision."""
    w = np.array([0.6, -0.48, 0.64]) * angle  # unit axis
    R = so3_exp(w)
    assert _is_rotation(R)
    np.testing.assert_allclose(so3_log(R), w, atol=1e-20, rtol=1e-6)


@pytest.mark.parametrize(
    "eps",
    [
        0.0,
        1e-9,
        1e-7,
        5e-7,
        2e-6,
        1e-5,
        1e-3,
        1e-2,
    ],
)
def test_so3_round_trip_near_pi(eps: float) -> None:
    """Angles at and just below pi, for several axes (axis-aligned, diagonal, random): error < 1e-6."""
    rng = np.random.default_rng(7)
    axes = [np.eye(3)[0], np.eye(3)[1], np.eye(3)[2], -np.eye(3)[2], np.ones(3) / np.sqrt(3)]
    axes += [_random_axis(rng) for _ in range(20)]
    for axis in axes:
        w = axis * (np.pi - eps)
        R = so3_exp(w)
        w_back = so3_log(R)
        # At exactly pi, w and -w are the same rotation; compare the rotations and the angle.
        np.testing.assert_allclose(so3_exp(w_back), R, atol=1e-6)
        assert np.linalg.norm(w_back) == pytest.approx(np.pi - eps, abs=1e-6)
        if eps >= 1e-5:
            np.testing.assert_allclose(w_back, w, atol=1e-6)


def test_so3_log_near_pi_regression() -> None:
    """Regression: 1.1e-6 rad below pi about (1, 1, 1)/sqrt(3) was off by ~1e-3 rad with an arccos angle."""
    w = np.ones(3) / np.sqrt(3) * (np.pi - 1.1e-6)
    err = float(np.linalg.norm(so3_log(so3_exp(w)) - w))
    assert err < 1e-6


# --------------------------------------------------------------------------------------------------
# SE(3)


def test_se3_exp_pure_translation_and_known_screw() -> None:
    """Zero rotation: exp([v, 0]) translates by v. Quarter turn about z with v = [1, 0, 0]."""
    T = se3_exp(np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(T, make_T(np.eye(3), [1.0, 2.0, 3.0]), atol=1e-15)
    th = np.pi / 2
    T = se3_exp(np.array([1.0, 0.0, 0.0, 0.0, 0.0, th]))
    # t = V v with V = I + (1-cos)/th^2 K + (th - sin)/th^3 K^2; for v = x: t = [sin th, 1 - cos th, 0] / th.
    np.testing.assert_allclose(T[:3, 3], [np.sin(th) / th, (1 - np.cos(th)) / th, 0.0], atol=1e-15)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])


@pytest.mark.parametrize("xi", _random_twists(30))
def test_se3_round_trip_random(xi: np.ndarray) -> None:
    """se3_log(se3_exp(xi)) == xi and se3_exp(se3_log(T)) == T."""
    T = se3_exp(xi)
    assert _is_rotation(T[:3, :3])
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-9)
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 5e-9])
def test_se3_round_trip_small_angle(angle: float) -> None:
    """Small rotation with a sizeable translation."""
    xi = np.concatenate([[0.5, -0.2, 1.0], np.array([0.0, 0.6, 0.8]) * angle])
    np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-14)


@pytest.mark.parametrize("eps", [1e-5, 1e-3, 1e-7])
def test_se3_round_trip_near_pi(eps: float) -> None:
    """Rotation angle just below pi."""
    xi = np.concatenate([[0.3, 0.1, -0.4], np.array([0.0, 0.6, 0.8]) * (np.pi - eps)])
    np.testing.assert_allclose(se3_exp(se3_log(se3_exp(xi))), se3_exp(xi), atol=1e-6)


@pytest.mark.parametrize("xi", _random_twists(10))
def test_se3_inv(xi: np.ndarray) -> None:
    """se3_inv(T) @ T == T @ se3_inv(T) == I and equals the general inverse."""
    T = se3_exp(xi)
    Ti = se3_inv(T)
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-12)


def test_make_T() -> None:
    """make_T places R and t and leaves the last row [0 0 0 1]."""
    R = so3_exp(np.array([0.1, 0.2, 0.3]))
    T = make_T(R, np.array([[1.0], [2.0], [3.0]]))
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


# --------------------------------------------------------------------------------------------------
# Quaternions and angles


def test_quat_of_known_rotations() -> None:
    """90 deg about z is (0, 0, sin 45, cos 45); identity is (0, 0, 0, 1); 180 deg about x is (1, 0, 0, 0)."""
    s = np.sqrt(0.5)
    np.testing.assert_allclose(R_to_quat_xyzw(so3_exp([0.0, 0.0, np.pi / 2])), [0, 0, s, s], atol=1e-15)
    np.testing.assert_allclose(R_to_quat_xyzw(np.eye(3)), [0, 0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(R_to_quat_xyzw(np.diag([1.0, -1.0, -1.0])), [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(quat_xyzw_to_R([0, 0, s, s]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    # -90 deg about z: w stays positive, z negative.
    np.testing.assert_allclose(R_to_quat_xyzw(so3_exp([0.0, 0.0, -np.pi / 2])), [0, 0, -s, s], atol=1e-15)


@pytest.mark.parametrize("xi", _random_twists(40, max_angle=np.pi))
def test_quat_round_trip_and_w_nonnegative(xi: np.ndarray) -> None:
    """R -> q -> R is exact, q is unit with w >= 0, and q matches the axis-angle formula up to sign."""
    w = xi[3:]
    R = so3_exp(w)
    q = R_to_quat_xyzw(R)
    assert q[3] >= 0.0
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(quat_xyzw_to_R(q), R, atol=1e-12)
    th = np.linalg.norm(w)
    expected = np.concatenate([np.sin(th / 2) * w / th, [np.cos(th / 2)]])
    np.testing.assert_allclose(q, expected, atol=1e-12)


def test_quat_sign_and_norm_normalised() -> None:
    """q and -q (and a scaled q) give the same R; the result of R_to_quat has w >= 0."""
    q = np.array([0.1, -0.5, 0.3, -0.8])
    R = quat_xyzw_to_R(q)
    np.testing.assert_allclose(quat_xyzw_to_R(-q), R, atol=1e-15)
    np.testing.assert_allclose(quat_xyzw_to_R(3.0 * q), R, atol=1e-15)
    np.testing.assert_allclose(R_to_quat_xyzw(R), -q / np.linalg.norm(q), atol=1e-14)


def test_quat_zero_norm_raises() -> None:
    """A zero quaternion has no rotation."""
    with pytest.raises(ValueError, match="zero norm"):
        quat_xyzw_to_R(np.zeros(4))


@pytest.mark.parametrize("deg", [0.0, 1.0, 45.0, 90.0, 135.0, 179.0, 180.0])
def test_rotation_angle_deg(deg: float) -> None:
    """Angle of a rotation of ``deg`` degrees about an arbitrary axis."""
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R = so3_exp(axis * np.radians(deg))
    # arccos of the trace: about 1e-6 deg of rounding at 180 deg is inherent.
    assert rotation_angle_deg(R) == pytest.approx(deg, abs=1e-5)
    assert rotation_angle_deg(R.T) == pytest.approx(deg, abs=1e-5)


# --------------------------------------------------------------------------------------------------
# GTSAM ordering


def test_twist_to_gtsam_order() -> None:
    """[v, omega] -> [omega, v]."""
    np.testing.assert_array_equal(twist_to_gtsam_order(np.arange(6.0)), [3, 4, 5, 0, 1, 2])
    np.testing.assert_array_equal(twist_to_gtsam_order(np.arange(6.0).reshape(6, 1)), [3, 4, 5, 0, 1, 2])


def test_cov_to_gtsam_order_index_mapping() -> None:
    """v_x variance (index 0) goes to index 3, omega_x (index 3) to index 0, cross terms follow."""
    cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    cov[0, 4] = cov[4, 0] = 0.5  # v_x / omega_y
    out = cov_to_gtsam_order(cov)
    np.testing.assert_array_equal(np.diag(out), [4.0, 5.0, 6.0, 1.0, 2.0, 3.0])
    assert out[3, 3] == 1.0
    assert out[3, 1] == out[1, 3] == 0.5
    assert np.count_nonzero(out - np.diag(np.diag(out))) == 2
    # Consistent with the twist reordering: P C P^T with P the twist permutation.
    P = np.stack([twist_to_gtsam_order(e) for e in np.eye(6)], axis=1)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    C = A @ A.T
    np.testing.assert_allclose(cov_to_gtsam_order(C), P @ C @ P.T, atol=1e-14)


@pytest.mark.parametrize("shape", [(6,), (3, 3), (6, 5), (36,), (1, 6, 6)])
def test_cov_to_gtsam_order_bad_shape(shape: tuple[int, ...]) -> None:
    """Anything but (6, 6) raises ValueError."""
    with pytest.raises(ValueError, match=r"\(6, 6\)"):
        cov_to_gtsam_order(np.zeros(shape))


@pytest.mark.parametrize("xi", _random_twists(15) + [np.array([0.1, 0.2, 0.3, 0.0, 0.0, 1e-10])])
def test_se3_exp_matches_gtsam(xi: np.ndarray) -> None:
    """se3_exp(xi) == gtsam.Pose3.Expmap(twist_to_gtsam_order(xi)) and logs agree."""
    gtsam = pytest.importorskip("gtsam")
    T_gtsam = gtsam.Pose3.Expmap(twist_to_gtsam_order(xi)).matrix()
    np.testing.assert_allclose(se3_exp(xi), T_gtsam, atol=1e-10)
    log_gtsam = gtsam.Pose3.Logmap(gtsam.Pose3(se3_exp(xi)))
    np.testing.assert_allclose(twist_to_gtsam_order(se3_log(se3_exp(xi))), log_gtsam, atol=1e-8)


def test_gtsam_translation_first_would_differ() -> None:
    """Sanity check that the ordering matters: feeding [v, omega] unconverted gives another pose."""
    gtsam = pytest.importorskip("gtsam")
    xi = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.3])
    assert not np.allclose(gtsam.Pose3.Expmap(xi).matrix(), se3_exp(xi), atol=1e-3)


def test_check_pose_accepts_rigid_and_returns_float64() -> None:
    T = se3_exp(np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6]))
    out = check_pose("T", T)
    assert out is T  # float64 input: no copy
    as_list = check_pose("T", T.tolist())
    assert as_list.dtype == np.float64 and np.array_equal(as_list, T)
    T32 = T.astype(np.float32)  # float32 rounding (~1e-7) is within the default tolerance
    assert check_pose("T", T32).dtype == np.float64


@pytest.mark.parametrize(
    ("T", "message"),
    [
        (np.eye(3), r"T_a_b must be a finite \(4, 4\) transform, got shape \(3, 3\)"),
        (np.zeros((4, 3)), "shape"),
        (np.where(np.eye(4) > 0, np.nan, 0.0), "non-finite"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "rotation"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), "rotation"),  # a reflection: orthonormal but det -1
        (np.eye(4) + np.eye(4)[:, [3]] @ np.eye(4)[[0]], "bottom row"),  # T[3, 0] = 1
    ],
)
def test_check_pose_rejects(T: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        check_pose("T_a_b", T)


def test_check_pose_tolerance() -> None:
    T = np.eye(4)
    T[0, 1] = 1e-6  # R^T R - I off by ~1e-6
    assert check_pose("T", T) is T
    with pytest.raises(ValueError, match="rotation"):
        check_pose("T", T, tol=1e-7)
    T = np.eye(4)
    T[3, 3] = 1.0 + 2e-5
    with pytest.raises(ValueError, match="bottom row"):
        check_pose("T", T)


def test_adjoint_moves_a_twist_across_a_transform() -> None:
    rng = np.random.default_rng(0)
    T = se3_exp(rng.normal(size=6))
    x = 1e-1 * rng.normal(size=6)
    np.testing.assert_allclose(T @ se3_exp(x) @ se3_inv(T), se3_exp(adjoint(T) @ x), atol=1e-12)
