"""Losses and error metrics of the monocular depth network (`cemslam.frontend.depth_net`).

Supervision is sensor depth, masked where it is invalid (0 / non-finite / outside the network's range):

* `scale_invariant_loss` (Eigen et al. 2014): with ``d = log(pred) - log(gt)`` over the valid pixels of each
  image, ``mean(d**2) - lam * mean(d)**2``, averaged over the images that have valid pixels. With ``lam = 1``
  (the default) this is the variance of ``d``: invariant to a global scale of the prediction; it rewards the
  right *shape* of the depth map.
* `berhu_loss` (reverse Huber, Laina et al. 2016): the metric term, on depth in metres: ``|e|`` for
  ``|e| <= c``, ``(e**2 + c**2) / (2 c)`` beyond, with ``c = 0.2 * max|e|`` of the batch (detached).
  It fixes the absolute scale that the front end needs (metres).
* `depth_metrics`: the usual error measures (AbsRel, RMSE, delta < 1.25) of a prediction, NumPy.

An empty mask gives a zero loss (still differentiable).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
import torch
from torch import Tensor

from cemslam.validation import Range, validate

__all__ = ["DepthLossWeights", "valid_mask", "scale_invariant_loss", "berhu_loss", "depth_losses", "depth_metrics"]


@dataclass
class DepthLossWeights:
    """Weights of the depth training loss ``si * L_SI + metric * L_berHu``."""

    si: Annotated[float, Range(ge=0)] = 1.0
    """Weight of the scale-invariant term (log space, no unit)."""
    si_lambda: Annotated[float, Range(ge=0, le=1)] = 1.0
    """Eigen's ``lambda`` in [0, 1]: 1 makes the term exactly scale invariant, 0 is plain log-MSE."""
    metric: Annotated[float, Range(ge=0)] = 1.0
    """Weight of the berHu term (metres)."""

    def __post_init__(self) -> None:
        validate(self, "loss")


def _check_shapes(pred: Tensor, gt: Tensor, valid: Tensor | None) -> None:
    if pred.ndim != 4 or pred.shape[1] != 1 or gt.shape != pred.shape:
        raise ValueError(f"prediction and ground truth must both be (B, 1, H, W), got {tuple(pred.shape)}, "
                         f"{tuple(gt.shape)}")
    if valid is not None and valid.shape != pred.shape:
        raise ValueError(f"valid must be {tuple(pred.shape)}, got {tuple(valid.shape)}")


def valid_mask(depth_gt: Tensor, depth_min_m: float = 0.0, depth_max_m: float = float("inf")) -> Tensor:
    """(B, 1, H, W) bool: finite sensor depth in ``(depth_min_m, depth_max_m]`` (metres; 0 = no reading)."""
    return torch.isfinite(depth_gt) & (depth_gt > max(depth_min_m, 0.0)) & (depth_gt <= depth_max_m)


def scale_invariant_loss(log_pred: Tensor, depth_gt: Tensor, valid: Tensor | None = None, lam: float = 1.0) -> Tensor:
    """Eigen's scale-invariant log loss.

    Args:
        log_pred: (B, 1, H, W) predicted log depth (natural log of metres).
        depth_gt: (B, 1, H, W) sensor depth, metres (0 = invalid).
        valid: (B, 1, H, W) bool/0-1 pixels to use; by default `valid_mask` of ``depth_gt``.
        lam: weight of the mean term, in [0, 1] (1: invariant to a global scale of the prediction).

    Returns:
        Scalar: ``mean_b [mean(d**2) - lam * mean(d)**2]`` over images with valid pixels (0 if none).
    """
    _check_shapes(log_pred, depth_gt, valid)
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lam must be in [0, 1], got {lam}")
    m = valid_mask(depth_gt) if valid is None else (valid.bool() & valid_mask(depth_gt))
    mf = m.to(log_pred.dtype)
    d = (log_pred - torch.where(m, depth_gt, torch.ones_like(depth_gt)).log()) * mf
    n = mf.sum(dim=(1, 2, 3))
    has = n > 0
    if not bool(has.any()):
        return (log_pred * 0.0).sum()
    n_safe = n.clamp_min(1.0)
    mean_d = d.sum(dim=(1, 2, 3)) / n_safe
    mean_d2 = d.square().sum(dim=(1, 2, 3)) / n_safe
    per_image = (mean_d2 - lam * mean_d.square()).clamp_min(0.0)
    return per_image[has].mean()


def berhu_loss(pred_m: Tensor, depth_gt: Tensor, valid: Tensor | None = None) -> Tensor:
    """Reverse Huber loss on depth in metres.

    Args:
        pred_m: (B, 1, H, W) predicted depth, metres.
        depth_gt: (B, 1, H, W) sensor depth, metres (0 = invalid).
        valid: (B, 1, H, W) bool/0-1 pixels to use; by default `valid_mask` of ``depth_gt``.

    Returns:
        Scalar, metres: mean berHu of ``pred - gt`` over the valid pixels of the batch (0 if none).
    """
    _check_shapes(pred_m, depth_gt, valid)
    m = valid_mask(depth_gt) if valid is None else (valid.bool() & valid_mask(depth_gt))
    if not bool(m.any()):
        return (pred_m * 0.0).sum()
    e = (pred_m - torch.where(m, depth_gt, pred_m.detach()))[m].abs()
    c = (0.2 * e.detach().max()).clamp_min(1e-6)
    loss = torch.where(e <= c, e, (e.square() + c * c) / (2 * c))
    return loss.mean()


def depth_losses(log_pred: Tensor, depth_gt: Tensor, valid: Tensor | None, weights: DepthLossWeights) -> dict[str, Tensor]:
    """The training loss: ``{"si", "metric", "total"}`` scalars (see the module docstring).

    Args:
        log_pred: (B, 1, H, W) predicted log depth; depth_gt: (B, 1, H, W) metres; valid: (B, 1, H, W) or None.
    """
    si = scale_invariant_loss(log_pred, depth_gt, valid, weights.si_lambda)
    metric = berhu_loss(log_pred.exp(), depth_gt, valid)
    return {"si": si, "metric": metric, "total": weights.si * si + weights.metric * metric}


def depth_metrics(pred_m: np.ndarray, depth_gt: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """Error of a depth prediction over the valid sensor pixels.

    Args:
        pred_m: (..., H, W) predicted depth, metres (> 0).
        depth_gt: same shape, sensor depth, metres (0 / non-finite = invalid).
        valid: optional bool mask of the same shape (combined with the sensor's validity).

    Returns:
        ``{"abs_rel": mean |p - g| / g, "rmse_m": sqrt(mean (p - g)**2), "delta1": fraction with
        max(p/g, g/p) < 1.25, "n_pixels"}`` (NaN values and 0 pixels when nothing is valid).
    """
    pred_m, depth_gt = np.asarray(pred_m, dtype=np.float64), np.asarray(depth_gt, dtype=np.float64)
    if pred_m.shape != depth_gt.shape:
        raise ValueError(f"prediction {pred_m.shape} and ground truth {depth_gt.shape} differ in shape")
    m = np.isfinite(depth_gt) & (depth_gt > 0) & np.isfinite(pred_m) & (pred_m > 0)
    if valid is not None:
        m &= np.asarray(valid, dtype=bool)
    if not m.any():
        nan = float("nan")
        return {"abs_rel": nan, "rmse_m": nan, "delta1": nan, "n_pixels": 0}
    p, g = pred_m[m], depth_gt[m]
    ratio = np.maximum(p / g, g / p)
    return {"abs_rel": float(np.mean(np.abs(p - g) / g)), "rmse_m": float(np.sqrt(np.mean((p - g) ** 2))),
            "delta1": float(np.mean(ratio < 1.25)), "n_pixels": int(m.sum())}
