"""The NumPy motion-field rows: known values and the first-order image motion of a rigid point motion."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.frontend.motion_field_np import motion_field_rows_np


def test_pure_translation_and_rotation_about_the_optical_axis() -> None:
    x, y, rho = np.array([10.0, -20.0]), np.array([5.0, 40.0]), np.array([0.5, 2.0])
    fx, fy = 300.0, 200.0
    Qt = motion_field_rows_np(x, y, rho, fx, fy)
    # tau = (1, 0, 0): v = (rho fx, 0).
    np.testing.assert_array_equal(Qt[:, 0, :], np.stack([rho * fx, np.zeros(2)]))
    # omega = (0, 0, 1): v = (-fx y / fy, fy x / fx), independent of depth.
    np.testing.assert_allclose(Qt[:, 5, :], np.stack([-fx * y / fy, fy * x / fx]), rtol=1e-15)


def test_rows_are_the_first_order_motion_of_the_projected_point() -> None:
    rng = np.random.default_rng(7)
    n = 40
    fx, fy = 290.0, 310.0
    x, y = rng.uniform(-160, 160, n), rng.uniform(-120, 120, n)
    Z = rng.uniform(0.5, 5.0, n)
    P = np.stack([x / fx * Z, y / fy * Z, Z])  # (3, N) metres
    Qt = motion_field_rows_np(x, y, 1.0 / Z, fx, fy)
    eps = 1e-6
    for k in range(6):
        twist = np.zeros(6)
        twist[k] = eps
        tau, omega = twist[:3, None], twist[3:]
        P1 = P + tau + np.cross(omega, P.T).T  # dX = tau + omega x X
        du = fx * P1[0] / P1[2] - x
        dv = fy * P1[1] / P1[2] - y
        np.testing.assert_allclose(Qt[0, k] * eps, du, atol=1e-9)
        np.testing.assert_allclose(Qt[1, k] * eps, dv, atol=1e-9)


def test_mismatched_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="share an"):
        motion_field_rows_np(np.zeros(3), np.zeros(4), np.zeros(3), 1.0, 1.0)
    with pytest.raises(ValueError, match="share an"):
        motion_field_rows_np(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), 1.0, 1.0)


def test_rows_written_into_a_used_buffer_are_the_same_bits() -> None:
    rng = np.random.default_rng(8)
    n = 30
    x, y = rng.uniform(-160, 160, n), rng.uniform(-120, 120, n)
    rho = rng.uniform(0.2, 2.0, n)
    fresh = motion_field_rows_np(x, y, rho, 290.0, 310.0)
    buf = rng.normal(size=(2, 6, n))  # (a previous iteration's values everywhere, the zero rows included)
    assert motion_field_rows_np(x, y, rho, 290.0, 310.0, out=buf) is buf
    assert buf.tobytes() == fresh.tobytes()
    with pytest.raises(ValueError, match="out must be"):
        motion_field_rows_np(x, y, rho, 290.0, 310.0, out=np.empty((2, 6, n + 1)))
    with pytest.raises(ValueError, match="out must be"):
        motion_field_rows_np(x, y, rho, 290.0, 310.0, out=np.empty((2, 6, n), np.float32))
