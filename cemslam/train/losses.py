"""Training losses of the CeMNet paper (sections 3-4), as differentiable torch functions.

Notation: ``img0 = I_t`` (reference), ``img1 = I_{t+delta}`` (current), ``flow = U^OF`` the predicted flow from
``img0`` to ``img1`` in pixels, so ``W(img1, flow)`` (`cemslam.frontend.warp.backward_warp`, ``img1`` sampled
at ``x + flow(x)``) should reproduce ``img0``.

Twist convention (shared with `cemslam.frontend.motion_field`): ``twist = [tau, omega]`` (B, 6), metres and
radians per frame, is the motion of *scene points in the reference camera frame* between ``img0`` and
``img1``, so ``se3_exp(twist) ~ T_cur_ref = T_1_0`` (maps points from the ``img0`` camera frame to the ``img1``
camera frame, cemslam twist order ``[v, omega]``); the camera's own motion ``T_0_1`` is its inverse.

Losses (each a scalar tensor):

* ``L_OF``  `loss_of`: photometric L1 of the flow warp.
* ``L_MF``  `loss_mf`: photometric L1 of the motion-field warp ``MF(rho, twist)``, masked by valid depth.
* ``L_OP``  `loss_op`: L1 distance between the flow and its projection ``MF(MF†(flow))``.
* ``L_trans``, ``L_rot`` `loss_trans`, `loss_rot`: supervised pose losses on ``R^d = (R^p)^-1 R^gt``.
* ``L_3DWARP`` `pose_warp_loss`: Net_POSE's self-supervised rigid 3D-warp loss.
* ``L_smooth`` `loss_smooth`: *not in the paper*, an optional first-order edge-aware flow smoothness
  (weight 0 = off by default).

Reductions: the per-pixel error is the L1 norm over channels (image channels, or the two flow components),
averaged over the pixels selected by the masks across the whole batch (a masked mean rather than the paper's
sum, so the weights do not depend on the image size). An empty mask gives 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import torch
from torch import Tensor

from cemslam.frontend.motion_field import fit_twist, motion_field
from cemslam.frontend.se3_torch import se3_exp, se3_inv, so3_angle
from cemslam.frontend.warp import backward_warp, rigid_flow
from cemslam.validation import Range, validate

__all__ = [
    "LossWeights",
    "masked_mean",
    "loss_of",
    "loss_mf",
    "loss_op",
    "loss_trans",
    "loss_rot",
    "loss_smooth",
    "cemnet_losses",
    "pose_warp_loss",
]


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


_Weight = Annotated[float, Range(ge=0)]
"""A loss weight: a number >= 0."""


@dataclass
class LossWeights:
    """Weights ``lambda`` of the combined loss (paper: ``lambda_OF, lambda_MF, lambda_OP = 1, 0.1, 0.1``).

    Attributes:
        of: weight of ``L_OF``.
        mf: weight of ``L_MF``.
        op: weight of ``L_OP``.
        trans: weight of the supervised ``L_trans`` (metres).
        rot: weight of the supervised ``L_rot`` (radians).
        smooth: weight of the edge-aware flow smoothness, an addition beyond the paper; 0 switches it off.
    """

    of: _Weight = 1.0
    mf: _Weight = 0.1
    op: _Weight = 0.1
    trans: _Weight = 1.0
    rot: _Weight = 1.0
    smooth: _Weight = 0.0

    def __post_init__(self) -> None:
        validate(self, "LossWeights")


def masked_mean(error: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean of ``error`` (B, 1, H, W) over ``mask`` (B, 1, H, W, non-negative weights); 0 for an empty mask."""
    if mask is None:
        return error.mean()
    _check(mask.shape == error.shape, f"mask must be {tuple(error.shape)}, got {tuple(mask.shape)}")
    m = mask.to(error.dtype)
    return (m * error).sum() / m.sum().clamp_min(torch.finfo(error.dtype).tiny)


def _photometric(img0: Tensor, img1: Tensor, flow: Tensor, mask: Tensor | None) -> Tensor:
    _check(img0.ndim == 4 and img1.shape == img0.shape,
           f"img0 and img1 must share a (B, C, H, W) shape, got {tuple(img0.shape)}, {tuple(img1.shape)}")
    warped, in_view = backward_warp(img1, flow)
    error = (img0.to(warped.dtype) - warped).abs().sum(dim=1, keepdim=True)
    if mask is not None:
        b, _, h, w = img0.shape
        _check(mask.shape == (b, 1, h, w), f"mask must be ({b}, 1, {h}, {w}), got {tuple(mask.shape)}")
        in_view = in_view * mask.to(in_view.dtype)
    return masked_mean(error, in_view)


def loss_of(img0: Tensor, img1: Tensor, flow: Tensor, mask: Tensor | None = None) -> Tensor:
    """``L_OF``: photometric L1 between ``img0`` and ``img1`` backward-warped by ``flow``.

    Args:
        img0: (B, C, H, W) reference image ``I_t`` (e.g. intensities in [0, 1]).
        img1: (B, C, H, W) current image ``I_{t+delta}``, sampled at ``x + flow(x)``.
        flow: (B, 2, H, W) flow from ``img0`` to ``img1``, pixels.
        mask: optional (B, 1, H, W) pixel weights (bool or 0/1 float).

    Returns:
        Scalar: mean over in-view (and masked) pixels of ``sum_c |img0 - W(img1, flow)|``, image units.
    """
    return _photometric(img0, img1, flow, mask)


def loss_mf(
    img0: Tensor, img1: Tensor, inv_depth: Tensor, twist: Tensor, intrinsics: Tensor, depth_valid: Tensor
) -> Tensor:
    """``L_MF``: photometric L1 of the motion-field warp ``W(img1, MF(rho, twist))``, masked by ``P_t``.

    Args:
        img0, img1: (B, C, H, W) reference and current images.
        inv_depth: (B, 1, H, W) reference inverse depth ``rho``, 1/metres.
        twist: (B, 6) ``[tau, omega]`` (module docstring convention), metres and radians per frame.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.
        depth_valid: (B, 1, H, W) ``P_t``, 1 (True) where the depth is valid.

    Returns:
        Scalar: mean over valid-depth, in-view pixels of ``sum_c |img0 - W(img1, MF(rho, twist))|``.
    """
    flow = motion_field(inv_depth, twist, intrinsics)
    return _photometric(img0, img1, flow, depth_valid)


def loss_op(
    flow: Tensor, inv_depth: Tensor, weights: Tensor, intrinsics: Tensor, twist: Tensor | None = None
) -> Tensor:
    """``L_OP``: L1 distance between the flow and its projection ``MF(rho, MF†(rho, flow, w))``.

    Args:
        flow: (B, 2, H, W) predicted flow ``U^OF``, pixels.
        inv_depth: (B, 1, H, W) inverse depth, 1/metres.
        weights: (B, 1, H, W) non-negative least-squares weights of ``MF†``; only pixels with weight > 0
            enter the mean.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.
        twist: optional precomputed ``MF†(rho, flow, weights)`` (B, 6) to avoid solving twice; it must keep
            its graph to ``flow`` for the gradients to be those of ``L_OP``.

    Returns:
        Scalar: mean over weighted pixels of ``|du - du_MF| + |dv - dv_MF|``, pixels.
    """
    weights = weights.to(flow.dtype)
    if twist is None:
        twist = fit_twist(inv_depth, flow, weights, intrinsics)
    projected = motion_field(inv_depth, twist, intrinsics)
    error = (flow - projected).abs().sum(dim=1, keepdim=True)
    return masked_mean(error, (weights > 0).to(flow.dtype))


def _relative_pose(T_pred: Tensor, T_gt: Tensor) -> Tensor:
    _check(T_pred.ndim == 3 and T_pred.shape[-2:] == (4, 4) and T_gt.shape == T_pred.shape,
           f"T_pred and T_gt must share a (B, 4, 4) shape, got {tuple(T_pred.shape)}, {tuple(T_gt.shape)}")
    dtype = torch.promote_types(T_pred.dtype, T_gt.dtype)
    return se3_inv(T_pred.to(dtype)) @ T_gt.to(dtype)


def loss_trans(T_pred: Tensor, T_gt: Tensor) -> Tensor:
    """``L_trans``: mean ``||t(R^d)||_2`` with ``R^d = (R^p)^-1 R^gt``.

    Args:
        T_pred, T_gt: (B, 4, 4) predicted and ground-truth transforms (same frames, e.g. ``T_cur_ref``).

    Returns:
        Scalar, metres (0 for an empty batch). The gradient at ``T_pred == T_gt`` is 0 (subgradient).
    """
    Rd = _relative_pose(T_pred, T_gt)
    if Rd.shape[0] == 0:
        return Rd.sum()
    return torch.linalg.vector_norm(Rd[:, :3, 3], dim=-1).mean()


def loss_rot(T_pred: Tensor, T_gt: Tensor, eps: float | None = None) -> Tensor:
    """``L_rot``: mean ``arccos(clamp((tr R^d_r - 1) / 2))`` with ``R^d = (R^p)^-1 R^gt``.

    The clamp uses the margin of `cemslam.frontend.se3_torch.so3_angle` (``[-1 + eps, 1 - eps]``) so the
    gradient stays finite; hence the value at ``T_pred == T_gt`` is ``~sqrt(2 eps)`` rather than exactly 0
    (1.4e-6 rad in float64, 1.4e-3 rad in float32), with zero gradient there.

    Args:
        T_pred, T_gt: (B, 4, 4) predicted and ground-truth transforms.
        eps: clamp margin (see `so3_angle`).

    Returns:
        Scalar, radians (0 for an empty batch).
    """
    Rd = _relative_pose(T_pred, T_gt)
    if Rd.shape[0] == 0:
        return Rd.sum()
    return so3_angle(Rd[:, :3, :3], eps=eps).mean()


def loss_smooth(flow: Tensor, img: Tensor, alpha: float = 10.0) -> Tensor:
    """Edge-aware first-order flow smoothness (an addition beyond the paper).

    ``mean(|d_x U| exp(-alpha |d_x I|)) + mean(|d_y U| exp(-alpha |d_y I|))`` with forward differences,
    ``|d U|`` summed over the two flow components and ``|d I|`` averaged over image channels.

    Args:
        flow: (B, 2, H, W) flow, pixels.
        img: (B, C, H, W) reference image whose edges relax the penalty (image units; ``alpha`` in
            1/image-units).
        alpha: edge sensitivity.

    Returns:
        Scalar, pixels per pixel.
    """
    _check(flow.ndim == 4 and flow.shape[1] == 2, f"flow must be (B, 2, H, W), got {tuple(flow.shape)}")
    b, _, h, w = flow.shape
    _check(img.ndim == 4 and img.shape[0] == b and img.shape[2:] == (h, w),
           f"img must be ({b}, C, {h}, {w}), got {tuple(img.shape)}")
    _check(h >= 2 and w >= 2, f"flow must be at least 2x2 pixels, got {h}x{w}")
    img = img.to(flow.dtype)
    fdx = (flow[..., :, 1:] - flow[..., :, :-1]).abs().sum(1)
    fdy = (flow[..., 1:, :] - flow[..., :-1, :]).abs().sum(1)
    idx = (img[..., :, 1:] - img[..., :, :-1]).abs().mean(1)
    idy = (img[..., 1:, :] - img[..., :-1, :]).abs().mean(1)
    return (fdx * torch.exp(-alpha * idx)).mean() + (fdy * torch.exp(-alpha * idy)).mean()


def cemnet_losses(
    img0: Tensor,
    img1: Tensor,
    flow: Tensor,
    inv_depth: Tensor,
    depth_valid: Tensor,
    intrinsics: Tensor,
    weights: LossWeights,
    T_gt: Tensor | None = None,
    supervised_mask: Tensor | None = None,
) -> dict[str, Tensor]:
    """The CeMNet training loss ``L = l_OF L_OF + l_MF L_MF + l_OP L_OP (+ supervised, + smoothness)``.

    The twist is fitted from the predicted flow, ``twist = MF†(rho, flow, P_t)`` (`fit_twist` with the
    depth-valid mask as weights), so ``L_MF``, ``L_OP`` and the supervised losses all back-propagate into
    ``flow`` through the least-squares solve.

    Twist convention: ``twist = [tau, omega]`` is the motion of scene points in the ``img0`` camera frame
    (metres, radians per frame) and ``T_pred = se3_exp(twist)`` is ``T_cur_ref`` = ``T_1_0`` (maps points from
    the ``img0`` to the ``img1`` camera frame); ``T_gt`` must be given in the same sense.

    Args:
        img0, img1: (B, C, H, W) reference ``I_t`` and current ``I_{t+delta}`` images.
        flow: (B, 2, H, W) predicted flow from ``img0`` to ``img1``, pixels.
        inv_depth: (B, 1, H, W) reference inverse depth, 1/metres (0 where unknown).
        depth_valid: (B, 1, H, W) ``P_t``, bool or 0/1 float.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.
        weights: the ``lambda`` weights.
        T_gt: optional (B, 4, 4) ground-truth ``T_cur_ref``; enables ``L_trans`` / ``L_rot``.
        supervised_mask: optional (B,) bool, which samples have a ground-truth pose (default: all, when
            ``T_gt`` is given). Supervised losses average over these samples only.

    Returns:
        Dict of scalar tensors ``"of"``, ``"mf"``, ``"op"``, ``"trans"``, ``"rot"``, ``"smooth"`` (terms that
        are off or unsupervised are zero tensors without gradient), ``"total"`` (the weighted sum) and
        ``"twist"`` (B, 6), detached, for logging.

    Raises:
        ValueError: on mismatched shapes.
    """
    _check(flow.ndim == 4 and flow.shape[1] == 2, f"flow must be (B, 2, H, W), got {tuple(flow.shape)}")
    b = flow.shape[0]
    valid = depth_valid.to(flow.dtype)
    twist = fit_twist(inv_depth, flow, valid, intrinsics)
    zero = flow.new_zeros(())
    out: dict[str, Tensor] = {
        "of": loss_of(img0, img1, flow),
        "mf": loss_mf(img0, img1, inv_depth, twist, intrinsics, valid),
        "op": loss_op(flow, inv_depth, valid, intrinsics, twist=twist),
        "trans": zero,
        "rot": zero,
        "smooth": loss_smooth(flow, img0) if weights.smooth > 0 else zero,
    }
    if T_gt is not None:
        _check(T_gt.shape == (b, 4, 4), f"T_gt must be ({b}, 4, 4), got {tuple(T_gt.shape)}")
        if supervised_mask is None:
            sel = torch.ones(b, dtype=torch.bool, device=flow.device)
        else:
            _check(supervised_mask.shape == (b,), f"supervised_mask must be ({b},), got {tuple(supervised_mask.shape)}")
            sel = supervised_mask.to(device=flow.device, dtype=torch.bool)
        if bool(sel.any()):
            T_pred = se3_exp(twist[sel])
            T_sel = T_gt.to(device=flow.device)[sel]
            out["trans"] = loss_trans(T_pred, T_sel)
            out["rot"] = loss_rot(T_pred, T_sel)
    total = zero
    for name in ("of", "mf", "op", "trans", "rot", "smooth"):
        lam = getattr(weights, name)
        if lam > 0:
            total = total + lam * out[name]
    out["total"] = total
    out["twist"] = twist.detach()
    return out


def pose_warp_loss(img0: Tensor, img1: Tensor, depth0: Tensor, T_cur_ref: Tensor, intrinsics: Tensor) -> Tensor:
    """``L_3DWARP``: Net_POSE's self-supervised rigid 3D-warp photometric loss.

    ``img1`` is sampled at the exact reprojection of each ``img0`` pixel (`rigid_flow`) and compared with
    ``img0``.

    Args:
        img0, img1: (B, C, H, W) reference and current images.
        depth0: (B, 1, H, W) reference depth, metres (0 = unknown).
        T_cur_ref: (B, 4, 4) predicted ``T_1_0`` (points from the ``img0`` to the ``img1`` camera frame).
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.

    Returns:
        Scalar: mean over pixels with valid depth, in front of the current camera and in view of
        ``sum_c |img0 - W(img1, rigid_flow)|``, image units.
    """
    flow, valid = rigid_flow(depth0, T_cur_ref, intrinsics)
    return _photometric(img0, img1, flow, valid)
