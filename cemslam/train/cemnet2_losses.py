"""The CeMNet^2 training loss (`cemnet2_losses`) and its pose-label pseudo-labels (`pose_consistency_labels`).

Training code: the two-layer model, its fit and its layer indices are `cemslam.frontend.segmentation`'s; the
single-layer terms (``L_OF``, the masked mean, the supervised pose losses) are `cemslam.train.losses`'.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from cemslam.frontend.se3_torch import se3_exp
from cemslam.frontend.segmentation import DYNAMIC, STATIC
from cemslam.frontend.warp import backward_warp, rigid_flow
from cemslam.train.losses import LossWeights, loss_of, loss_rot, loss_smooth, loss_trans, masked_mean

__all__ = ["cemnet2_losses", "pose_consistency_labels"]


def _check(cond: bool, msg: str) -> None:
    """Raise `ValueError` with ``msg`` unless ``cond``."""
    if not cond:
        raise ValueError(msg)


@torch.no_grad()
def pose_consistency_labels(
    img0: Tensor, img1: Tensor, inv_depth0: Tensor, inv_depth1: Tensor, T_cur_ref: Tensor, intrinsics: Tensor,
    photo_hi: float = 0.15, photo_lo: float = 0.05, depth_hi_m: float = 0.015, depth_lo_m: float = 0.005,
) -> tuple[Tensor, Tensor]:
    """Dynamic/static pseudo-labels of frame 0 from a known camera motion (no masks involved).

    Each frame-0 pixel with depth is moved rigidly by ``T_cur_ref`` (`rigid_flow`); there ``img1`` and frame
    1's depth are sampled. A static surface point is then photo-consistent and its predicted depth matches.

    Args:
        img0, img1: (B, 3, H, W) in [0, 1]; inv_depth0, inv_depth1: (B, 1, H, W) 1/metres (0 = invalid);
        T_cur_ref: (B, 4, 4) camera motion (frame 0 to frame 1 points); intrinsics: (B, 4) pixels.
        photo_hi, photo_lo: summed absolute RGB difference above which a pixel is dynamic / below which static.
        depth_hi_m, depth_lo_m: the same for the depth disagreement, metres.

    Returns:
        ``(positive, negative)``: (B, 1, H, W) float 0/1; positive = dynamic (photometric *or* depth
        inconsistent), negative = static (both consistent); pixels that are neither (or without depth, or
        leaving the image) are ignored.
    """
    depth0 = torch.where(inv_depth0 > 0, 1.0 / inv_depth0.clamp_min(1e-6), torch.zeros_like(inv_depth0))
    depth1 = torch.where(inv_depth1 > 0, 1.0 / inv_depth1.clamp_min(1e-6), torch.zeros_like(inv_depth1))
    flow, valid = rigid_flow(depth0, T_cur_ref, intrinsics)
    warped, in_view = backward_warp(img1, flow)
    photo = (img0 - warped).abs().sum(1, keepdim=True)
    # Predicted frame-1 depth of each point: z of T_cur_ref X (from the flow's geometry).
    b, _, h, w = depth0.shape
    fx, fy, cx, cy = (intrinsics[:, i].view(b, 1, 1, 1) for i in range(4))
    v, u = torch.meshgrid(torch.arange(h, dtype=depth0.dtype), torch.arange(w, dtype=depth0.dtype), indexing="ij")
    X = torch.cat([(u - cx) / fx * depth0, (v - cy) / fy * depth0, depth0], 1).reshape(b, 3, -1)
    z1 = (T_cur_ref[:, 2:3, :3] @ X + T_cur_ref[:, 2:3, 3:4]).reshape(b, 1, h, w)
    d1, _ = backward_warp(depth1, flow)
    d1_ok, _ = backward_warp((depth1 > 0).to(depth1.dtype), flow)
    ddepth = torch.where(d1_ok > 0.999, (d1 - z1).abs(), torch.zeros_like(z1))
    ok = valid * in_view
    pos = ((photo > photo_hi) | (ddepth > depth_hi_m)).to(img0.dtype) * ok
    neg = ((photo < photo_lo) & (ddepth < depth_lo_m)).to(img0.dtype) * ok * (1 - pos)
    return pos, neg


def cemnet2_losses(
    img0: Tensor, img1: Tensor, out: dict[str, Tensor | list[Tensor]], depth_valid: Tensor, weights: LossWeights,
    seg_area: float = 0.01, tau: float = 1.0, T_gt: Tensor | None = None, supervised_mask: Tensor | None = None,
    bootstrap: float = 0.0, bootstrap_px: float = 1.0, pose_seg: float = 0.0,
    inv_depth0: Tensor | None = None, inv_depth1: Tensor | None = None, intrinsics: Tensor | None = None,
    static_scene: Tensor | None = None,
) -> dict[str, Tensor]:
    """The CeMNet^2 training loss.

    ``L = l_OF L_OF + l_MF L_MF(U) + l_OP |flow - U| + seg_area mean(P_d) (+ L_trans/L_rot on T_s, + smooth)``
    with the composite motion field ``U`` of `CeMNet2.forward`; ``L_MF`` is masked by ``P_t`` and the
    supervised terms compare ``exp(T_s)`` with ``T_gt`` (``T_cur_ref``).

    Args:
        img0, img1: (B, 3, H, W) reference and current images.
        out: the output of `CeMNet2.forward`.
        depth_valid: (B, 1, H, W) ``P_t``.
        weights: loss weights (``of, mf, op, trans, rot, smooth``).
        seg_area: weight of the area prior on the dynamic layer (0: off).
        tau: temperature of the soft probabilities of the area prior.
        T_gt: optional (B, 4, 4) ground truth ``T_cur_ref``; supervised_mask: optional (B,) bool.
        bootstrap: weight of the bootstrap term (0: off): binary cross-entropy of the dynamic-layer logit
            against the pseudo-label ``|residual| > bootstrap_px`` of the robust single-motion fit (no ground
            truth). Without it the dynamic layer starts empty, its damped twist is zero, and the
            straight-through gradient never finds the moving objects; the trainer decays it to 0.
        bootstrap_px: pseudo-label threshold, pixels.
        pose_seg: weight of the pose-label segmentation term (0: off; needs ``T_gt``, ``inv_depth0``,
            ``inv_depth1``, ``intrinsics``): on the supervised samples only, the known camera motion warps
            ``img1`` and frame 1's depth rigidly onto frame 0 (`pose_consistency_labels`); pixels that the
            rigid warp does not explain are labelled dynamic, consistent ones static, the rest ignored, and the
            dynamic-layer logit gets a class-balanced binary cross-entropy towards these labels. It uses nothing but the
            pose labels of semi-supervision (no masks) and is an addition to the paper.
        inv_depth0, inv_depth1: (B, 1, H, W) inverse depths, 1/metres; intrinsics: (B, 4) pixels.
        static_scene: optional (B,) bool, samples of a recording in which nothing moves: the pose-label term labels
            every pixel with depth static there, whatever the colours say (blur and lighting change them from frame
            to frame, which the rigid warp would call dynamic).

    Returns:
        Scalars ``of, mf, op, area, boot, pose_seg, trans, rot, smooth, total`` and ``dyn_fraction`` (hard, for logging).
    """
    flow, composite, logits = out["flow"], out["composite"], out["logits"]
    assert isinstance(flow, Tensor) and isinstance(composite, Tensor) and isinstance(logits, Tensor)
    b = flow.shape[0]
    valid = depth_valid.to(flow.dtype)
    zero = flow.new_zeros(())
    p_dyn = torch.softmax(logits / tau, dim=1)[:, DYNAMIC:DYNAMIC + 1]
    seg = out["seg"]
    assert isinstance(seg, Tensor)
    terms: dict[str, Tensor] = {
        "of": loss_of(img0, img1, flow),
        "mf": loss_of(img0, img1, composite, valid),
        "op": masked_mean((flow - composite).abs().sum(dim=1, keepdim=True), valid),
        "area": masked_mean(p_dyn, valid),
        "boot": zero,
        "pose_seg": zero,
        "trans": zero,
        "rot": zero,
        "smooth": loss_smooth(flow, img0) if weights.smooth > 0 else zero,
    }
    if T_gt is not None:
        _check(T_gt.shape == (b, 4, 4), f"T_gt must be ({b}, 4, 4), got {tuple(T_gt.shape)}")
        sel = (torch.ones(b, dtype=torch.bool, device=flow.device) if supervised_mask is None
               else supervised_mask.to(device=flow.device, dtype=torch.bool))
        if bool(sel.any()):
            twist_s = out["twist_static"]
            assert isinstance(twist_s, Tensor)
            T_pred = se3_exp(twist_s[sel])
            T_sel = T_gt.to(device=flow.device)[sel]
            terms["trans"] = loss_trans(T_pred, T_sel)
            terms["rot"] = loss_rot(T_pred, T_sel)
            if pose_seg > 0 and inv_depth0 is not None and inv_depth1 is not None and intrinsics is not None:
                pos, neg = pose_consistency_labels(img0[sel], img1[sel], inv_depth0[sel], inv_depth1[sel], T_sel,
                                                   intrinsics[sel])
                if static_scene is not None:
                    still = static_scene.to(device=flow.device, dtype=torch.bool)[sel].view(-1, 1, 1, 1)
                    pos = torch.where(still, torch.zeros_like(pos), pos)
                    neg = torch.where(still, valid[sel], neg)
                margin = (logits[:, DYNAMIC:DYNAMIC + 1] - logits[:, STATIC:STATIC + 1])[sel]
                bce = F.binary_cross_entropy_with_logits(margin, pos, reduction="none")
                # Class balance: the few dynamic labels weigh as much as the many static ones (up to 10x).
                w_pos = (neg.sum() / pos.sum().clamp_min(1.0)).clamp(1.0, 10.0)
                terms["pose_seg"] = masked_mean(bce, w_pos * pos + neg)
    total = zero
    for name in ("of", "mf", "op", "trans", "rot", "smooth"):
        lam = getattr(weights, name)
        if lam > 0:
            total = total + lam * terms[name]
    if seg_area > 0:
        total = total + seg_area * terms["area"]
    if pose_seg > 0:
        total = total + pose_seg * terms["pose_seg"]
    if bootstrap > 0:
        res = out["residual"]
        assert isinstance(res, Tensor)
        label = (res.norm(dim=1, keepdim=True) > bootstrap_px).to(logits.dtype) * valid
        margin = logits[:, DYNAMIC:DYNAMIC + 1] - logits[:, STATIC:STATIC + 1]
        bce = F.binary_cross_entropy_with_logits(margin, label, reduction="none")
        terms["boot"] = masked_mean(bce, valid)
        total = total + bootstrap * terms["boot"]
    terms["total"] = total
    terms["dyn_fraction"] = masked_mean(seg[:, DYNAMIC:DYNAMIC + 1].detach(), valid)
    return terms
