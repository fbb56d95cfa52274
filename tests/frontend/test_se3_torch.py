"""Torch SE(3): agrees with `cemslam.geometry.lie` in float64, small-angle branch, gradients, angle extraction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cemslam.frontend.se3_torch import se3_exp, se3_inv, so3_angle, so3_exp
from cemslam.geometry import lie


def _twists() -> torch.Tensor:
    rng = np.random.default_rng(0)
    big = rng.normal(size=(4, 6)) * np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0])
    rows = [
        *big,
        np.zeros(6),
        np.array([0.1, -0.2, 0.3, 1e-9, -2e-9, 3e-9]),
        np.array([0.1, -0.2, 0.3, 0.0199, 0.0, 0.0]),  # just below the float64 threshold
        np.array([0.1, -0.2, 0.3, 0.0201, 0.0, 0.0]),  # just above
        np.array([0.0, 0.0, 0.0, 0.0, 0.0, 3.1]),  # near pi
    ]
    return torch.tensor(np.stack(rows), dtype=torch.float64)


def test_se3_exp_matches_numpy_float64() -> None:
    xi = _twists()
    T = se3_exp(xi)
    assert T.shape == (xi.shape[0], 4, 4) and T.dtype == torch.float64
    for i in range(xi.shape[0]):
        np.testing.assert_allclose(T[i].numpy(), lie.se3_exp(xi[i].numpy()), atol=1e-13, rtol=0)


def test_so3_exp_is_rotation_block() -> None:
    xi = _twists()
    assert torch.allclose(so3_exp(xi[:, 3:]), se3_exp(xi)[:, :3, :3], atol=0, rtol=0)


def test_float32_dtype_and_accuracy() -> None:
    xi = _twists()
    T32 = se3_exp(xi.float())
    assert T32.dtype == torch.float32
    assert torch.allclose(T32.double(), se3_exp(xi), atol=2e-6, rtol=0)


def test_inverse() -> None:
    T = se3_exp(_twists())
    eye = torch.eye(4, dtype=torch.float64).expand_as(T)
    assert torch.allclose(se3_inv(T) @ T, eye, atol=1e-13)
    assert torch.allclose(T @ se3_inv(T), eye, atol=1e-13)
    np.testing.assert_allclose(se3_inv(T)[0].numpy(), lie.se3_inv(T[0].numpy()), atol=1e-14)


def test_gradcheck_generic_and_zero_angle() -> None:
    xi = torch.tensor(
        [[0.1, -0.2, 0.3, 0.4, -0.5, 0.6], [0.1, -0.2, 0.3, 1e-4, 2e-4, -1e-4], [0.2, 0.1, 0.0, 0.0, 0.0, 0.0]],
        dtype=torch.float64,
        requires_grad=True,
    )
    assert torch.autograd.gradcheck(se3_exp, (xi,), eps=1e-6, atol=1e-7)
    zero = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    se3_exp(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()


def test_so3_angle() -> None:
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(5, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([0.05, 0.3, 1.0, 2.0, 3.0])
    w = torch.tensor(axes * angles[:, None])
    got = so3_angle(so3_exp(w))
    assert got.shape == (5,)
    assert torch.allclose(got, torch.tensor(angles), atol=1e-9, rtol=0)
    # identity: the clamp margin floors the angle near sqrt(2 eps) and keeps the gradient finite
    R = torch.eye(3, dtype=torch.float64)[None].clone().requires_grad_(True)
    a = so3_angle(R)
    assert float(a.detach()) < 2e-6
    a.sum().backward()
    assert torch.isfinite(R.grad).all()


@pytest.mark.parametrize(
    "fn, arg",
    [
        (se3_exp, torch.zeros(6)),
        (se3_exp, torch.zeros(2, 7)),
        (se3_inv, torch.zeros(2, 3, 4)),
        (so3_angle, torch.zeros(4, 4)),
    ],
)
def test_bad_shapes_raise(fn, arg) -> None:
    with pytest.raises(ValueError):
        fn(arg)
