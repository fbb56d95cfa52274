"""CeMNet^2: static/dynamic two-layer motion segmentation (the paper's Section 3.3).

A small U-net (`SegNet`, "Net_SEG") predicts two logits per pixel, layer 0 = static background (the camera
motion), layer 1 = dynamic objects. The assignment is *hard*: a straight-through Gumbel-softmax
(`gumbel_softmax_st`) is one-hot in the forward pass and back-propagates the gradient of the soft
(tempered) softmax. Each layer's rigid motion is fitted by the weighted least squares ``MF†`` with its mask
times the depth validity as weights (`two_layer_fit`), and the composite motion field

    U = Seg_s MF(rho, T_s) + Seg_d MF(rho, T_d)

replaces the single-layer motion field in ``L_MF`` (photometric warp) and ``L_OP`` (distance to the
network's flow), see `cemslam.train.cemnet2_losses`. The static layer's twist ``T_s`` is the camera motion (same
convention as `cemslam.frontend.motion_field`: ``exp(T_s) = T_cur_ref``).

Inputs of Net_SEG (all at the training resolution, flow inputs detached so the segmentation does not pull
the flow): both RGB frames, the reference inverse depth and its validity, the network's flow, and the
residual of that flow against its robust single-motion fit (`robust_single_fit`: a few Huber IRLS steps of
``MF†``), which makes independently moving regions stand out. The residual input is an addition to the
paper (switch: ``SegNetConfig.use_residual``).

Symmetry breaking: the losses above are symmetric in which layer is called static. The paper breaks the
symmetry with a few pose labels (``--supervised-fraction``: ``L_trans``/``L_rot`` on ``T_s``); we add a
switchable area prior ``seg_area * mean(P_dynamic)`` (soft probabilities) that keeps the dynamic layer the
smaller one, so a self-supervised run also settles on "background = layer 0".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cemslam.frontend import motion_field as mf
from cemslam.frontend.flow_net import FlowNet, FlowNetConfig
from cemslam.validation import Range, validate

STATIC, DYNAMIC = 0, 1
"""Layer indices of the segmentation."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


# ------------------------------------------------------------------------------------------ Gumbel


def gumbel_softmax_st(
    logits: Tensor, tau: float = 1.0, noise: bool = True, dim: int = 1, generator: torch.Generator | None = None
) -> Tensor:
    """Hard straight-through Gumbel-softmax along ``dim``.

    Forward: ``one_hot(argmax(logits + g))`` with Gumbel noise ``g`` (``noise=False``: ``g = 0``, the
    deterministic argmax used at inference). Backward: the gradient of ``softmax((logits + g) / tau)``.

    Args:
        logits: (B, K, H, W) (any shape; ``dim`` is the class axis), unnormalised log-probabilities.
        tau: softmax temperature (> 0) of the backward pass.
        noise: add Gumbel(0, 1) noise (sampling) or not (argmax).
        dim: class axis.
        generator: optional torch generator of the noise.

    Returns:
        Tensor of ``logits``' shape whose values are exactly one-hot along ``dim``, differentiable in
        ``logits`` through the soft probabilities.
    """
    _check(tau > 0, f"tau must be > 0, got {tau}")
    z = logits
    if noise:
        u = torch.rand(logits.shape, generator=generator, dtype=logits.dtype, device=logits.device)
        z = logits - torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))
    soft = torch.softmax(z / tau, dim=dim)
    hard = F.one_hot(z.argmax(dim=dim), logits.shape[dim]).movedim(-1, dim).to(soft.dtype)
    return hard - soft.detach() + soft


# ------------------------------------------------------------------------------------------ fits


class LayerFitter:
    """Weighted ``MF†`` fits and motion fields of one batch, sharing the motion-field matrix ``Q``.

    ``fit`` solves ``(H_w + damping * diag(H_ref)) T = g_w`` where ``H_w, g_w`` are the normal equations of
    the given weights and ``H_ref`` those of ``ref_weights`` (e.g. all valid pixels, so the ridge has the
    problem's own scale): a layer that covers few or no pixels gets a well-defined twist (0 when empty).

    Args:
        inv_depth: (B, 1, H, W), 1/metres.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.
        ref_weights: (B, 1, H, W), non-negative, the scale reference of the ridge.
        damping: relative ridge strength.
    """

    def __init__(self, inv_depth: Tensor, intrinsics: Tensor, ref_weights: Tensor, damping: float = 1e-6,
                 _grid_scale: float = 1.0) -> None:
        _check(inv_depth.ndim == 4 and inv_depth.shape[1] == 1,
               f"inv_depth must be (B, 1, H, W), got {tuple(inv_depth.shape)}")
        b, _, h, w = inv_depth.shape
        _check(intrinsics.shape == (b, 4), f"intrinsics must be ({b}, 4), got {tuple(intrinsics.shape)}")
        _check(ref_weights.shape == (b, 1, h, w), f"ref_weights must be ({b}, 1, {h}, {w}), got {tuple(ref_weights.shape)}")
        self.shape = (b, h, w)
        x, y = mf.pixel_grid(h, w, intrinsics.to(inv_depth.dtype))
        x, y = x * _grid_scale, y * _grid_scale  # a subsampled grid (internal: `robust_single_fit`)
        Q = mf.motion_field_matrix(x.expand(b, -1), y.expand(b, -1), inv_depth.reshape(b, -1), intrinsics)
        self.Qf = Q.reshape(b, -1, 6)  # (B, 2N, 6), rows u0, v0, u1, v1, ...
        ref = (self.Qf.square() * self._rows(ref_weights)[..., None]).sum(1)
        self.ridge = damping * ref + torch.finfo(Q.dtype).eps * (ref.amax(-1, keepdim=True) + 1.0)

    def _rows(self, weights: Tensor) -> Tensor:
        b, h, w = self.shape
        _check(weights.shape == (b, 1, h, w), f"weights must be ({b}, 1, {h}, {w}), got {tuple(weights.shape)}")
        return weights.reshape(b, -1).to(self.Qf.dtype).repeat_interleave(2, dim=1)

    def fit(self, flow: Tensor, weights: Tensor) -> Tensor:
        """Damped ``MF†``: (B, 2, H, W) flow (pixels), (B, 1, H, W) weights -> (B, 6) twist ``[tau, omega]``."""
        b, h, w = self.shape
        _check(flow.shape == (b, 2, h, w), f"flow must be ({b}, 2, {h}, {w}), got {tuple(flow.shape)}")
        Qw = self.Qf * self._rows(weights)[..., None]
        Qw_t = Qw.transpose(1, 2)
        U = flow.to(self.Qf.dtype).reshape(b, 2, -1).permute(0, 2, 1).reshape(b, -1, 1)
        H = Qw_t @ self.Qf + torch.diag_embed(self.ridge)
        return mf.solve_normal_equations(H, (Qw_t @ U)[..., 0])

    def field(self, twist: Tensor) -> Tensor:
        """``MF(rho, T)``: (B, 6) twist -> (B, 2, H, W) flow, pixels."""
        b, h, w = self.shape
        return (self.Qf @ twist.to(self.Qf.dtype)[..., None]).reshape(b, h, w, 2).permute(0, 3, 1, 2)


def fit_twist_damped(
    inv_depth: Tensor, flow: Tensor, weights: Tensor, intrinsics: Tensor, damping_weights: Tensor,
    damping: float = 1e-6,
) -> Tensor:
    """``MF†`` with a ridge towards the zero twist (see `LayerFitter`).

    Args:
        inv_depth: (B, 1, H, W), 1/metres; flow: (B, 2, H, W), pixels; weights: (B, 1, H, W) >= 0;
        intrinsics: (B, 4) pixels; damping_weights: (B, 1, H, W) >= 0, the ridge's scale reference.

    Returns:
        twist: (B, 6) ``[tau, omega]``.
    """
    return LayerFitter(inv_depth, intrinsics, damping_weights, damping).fit(flow, weights)


@torch.no_grad()
def robust_single_fit(
    inv_depth: Tensor, flow: Tensor, valid: Tensor, intrinsics: Tensor, iterations: int = 6, k_px: float = 0.3,
    fitter: LayerFitter | None = None, stride: int = 4,
) -> tuple[Tensor, Tensor]:
    """One rigid motion for the whole image by IRLS on ``MF†`` (no gradient).

    Two Huber iterations from the least-squares start, then Cauchy (redescending, so that a moving object
    covering a sizeable part of the image loses its pull on the fit).

    Args:
        inv_depth: (B, 1, H, W), 1/metres; flow: (B, 2, H, W), pixels; valid: (B, 1, H, W) 0/1;
        intrinsics: (B, 4).
        iterations: IRLS iterations after the plain least-squares start.
        k_px: kernel width (Huber, then Cauchy), pixels.
        fitter: a `LayerFitter` of these inputs to reuse (optional).
        stride: the IRLS uses every ``stride``-th pixel in x and y.

    Returns:
        ``(twist (B, 6), residual (B, 2, H, W) pixels = flow - MF(rho, twist))``.
    """
    w = valid.to(flow.dtype)
    full = fitter if fitter is not None else LayerFitter(inv_depth, intrinsics, w)
    # The IRLS runs on every ``stride``-th pixel (the twist of 1/16 of the pixels is as good, 16x cheaper).
    st = max(1, int(stride))
    Ks = intrinsics.clone()
    Ks[:, 2:] = intrinsics[:, 2:] / st  # pixel u = st * u' keeps x = u - cx exact when fx, fy are kept
    sub = lambda t: t[..., ::st, ::st]  # noqa: E731
    fs, ws = sub(flow), sub(w)
    fit = LayerFitter(sub(inv_depth), Ks, ws, _grid_scale=float(st))
    twist = fit.fit(fs, ws)
    for it in range(iterations):
        r = (fs - fit.field(twist)).norm(dim=1, keepdim=True)
        if it < 2:
            wk = ws * torch.where(r <= k_px, torch.ones_like(r), k_px / r.clamp_min(1e-9))
        else:
            wk = ws / (1.0 + (r / k_px) ** 2)
        twist = fit.fit(fs, wk)
    return twist, flow - full.field(twist).to(flow.dtype)


def two_layer_fit(
    inv_depth: Tensor, flow: Tensor, seg: Tensor, valid: Tensor, intrinsics: Tensor, damping: float = 1e-6,
    fitter: LayerFitter | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Fit one rigid motion per layer and compose the motion field.

    Args:
        inv_depth: (B, 1, H, W), 1/metres.
        flow: (B, 2, H, W), pixels (the flow the motions are fitted to).
        seg: (B, 2, H, W) layer masks (one-hot, or soft), channel 0 static, 1 dynamic.
        valid: (B, 1, H, W) depth validity ``P_t``, 0/1.
        intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.
        damping: ridge of `LayerFitter`.
        fitter: a `LayerFitter` of these inputs to reuse (optional; ``damping`` is then its own).

    Returns:
        ``(twist_static (B, 6), twist_dynamic (B, 6), composite (B, 2, H, W) pixels)``, with
        ``composite = seg_s MF(rho, T_s) + seg_d MF(rho, T_d)``; differentiable in ``flow`` and ``seg``.
    """
    b, _, h, w = inv_depth.shape
    _check(seg.shape == (b, 2, h, w), f"seg must be ({b}, 2, {h}, {w}), got {tuple(seg.shape)}")
    v = valid.to(flow.dtype)
    fit = fitter if fitter is not None else LayerFitter(inv_depth, intrinsics, v, damping)
    s, d = seg[:, STATIC:STATIC + 1], seg[:, DYNAMIC:DYNAMIC + 1]
    twist_s = fit.fit(flow, s * v)
    twist_d = fit.fit(flow, d * v)
    composite = s * fit.field(twist_s) + d * fit.field(twist_d)
    return twist_s, twist_d, composite.to(flow.dtype)


# ------------------------------------------------------------------------------------------ Net_SEG


@dataclass
class SegNetConfig:
    """Net_SEG hyper-parameters."""

    base_channels: Annotated[int, Range(ge=2)] = 8
    """Channels of the first level (doubled per level, capped at 4x)."""
    levels: Annotated[int, Range(ge=1, le=6)] = 3
    """Stride-2 downsamplings of the U-net after its stride-2 stem (the logits are predicted at half
    resolution and upsampled bilinearly); H, W must be divisible by ``2**(levels + 1)``."""
    use_residual: bool = True
    """Feed the residual of the flow against its robust single-motion fit (see the module docstring)."""
    flow_scale_px: Annotated[float, Range(gt=0)] = 8.0
    """Flow and residual inputs are divided by this, pixels."""
    init_dynamic_prob: Annotated[float, Range(gt=0, lt=1)] = 0.018
    """Probability of the dynamic layer at initialisation (bias of the last layer), in (0, 1)."""

    def __post_init__(self) -> None:
        validate(self)


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), nn.LeakyReLU(0.1),
                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.LeakyReLU(0.1))


class SegNet(nn.Module):
    """Net_SEG: a small U-net predicting (B, 2, H, W) static/dynamic logits.

    Input channels: ``rgb0 - 0.5, rgb1 - 0.5`` (6), ``inv_depth0`` and its validity (2), ``flow /
    flow_scale_px`` (2) and, with ``use_residual``, ``residual / flow_scale_px`` plus ``log1p(|residual|)``
    (3): 10 or 13 channels.
    """

    def __init__(self, config: SegNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else SegNetConfig()
        self.in_channels = 13 if cfg.use_residual else 10
        ch = [min(cfg.base_channels * 2**k, 4 * cfg.base_channels) for k in range(cfg.levels + 1)]
        self.stem = _block(self.in_channels, ch[0], stride=2)
        self.down = nn.ModuleList(_block(ch[k], ch[k + 1], stride=2) for k in range(cfg.levels))
        self.up = nn.ModuleList(_block(ch[k + 1] + ch[k], ch[k]) for k in range(cfg.levels))
        self.head = nn.Conv2d(ch[0], 2, 1)
        nn.init.normal_(self.head.weight, std=1e-3)
        with torch.no_grad():  # start: (mostly) static, logit margin log(p / (1 - p))
            half = 0.5 * math.log((1.0 - cfg.init_dynamic_prob) / cfg.init_dynamic_prob)
            self.head.bias.copy_(torch.tensor([half, -half]))

    def make_inputs(self, rgb0: Tensor, rgb1: Tensor, inv_depth0: Tensor, valid0: Tensor, flow: Tensor,
                    intrinsics: Tensor, fitter: LayerFitter | None = None, residual: Tensor | None = None) -> Tensor:
        """The (B, C, H, W) input tensor (flow detached); arguments as in `forward`."""
        s = float(self.config.flow_scale_px)
        flow = flow.detach()
        parts = [rgb0 - 0.5, rgb1 - 0.5, inv_depth0, valid0.to(rgb0.dtype), flow / s]
        if self.config.use_residual:
            res = residual
            if res is None:
                _, res = robust_single_fit(inv_depth0, flow, valid0.to(flow.dtype), intrinsics, fitter=fitter)
            res = res.detach() * valid0
            parts += [res / s, torch.log1p(res.norm(dim=1, keepdim=True))]
        return torch.cat(parts, dim=1)

    def forward(self, rgb0: Tensor, rgb1: Tensor, inv_depth0: Tensor, valid0: Tensor, flow: Tensor,
                intrinsics: Tensor, fitter: LayerFitter | None = None, residual: Tensor | None = None) -> Tensor:
        """Layer logits.

        Args:
            rgb0, rgb1: (B, 3, H, W) in [0, 1]; H, W divisible by ``2**levels``.
            inv_depth0: (B, 1, H, W) reference inverse depth, 1/metres (0 = invalid).
            valid0: (B, 1, H, W) 0/1 depth validity.
            flow: (B, 2, H, W) flow from frame 0 to frame 1, pixels.
            intrinsics: (B, 4) ``fx, fy, cx, cy``, pixels.
            fitter: optional `LayerFitter` of ``inv_depth0``/``intrinsics`` to reuse.
            residual: optional precomputed `robust_single_fit` residual (B, 2, H, W) of ``flow``, pixels.

        Returns:
            (B, 2, H, W) logits, channel 0 static, 1 dynamic.
        """
        m = 2 ** (self.config.levels + 1)
        _check(rgb0.ndim == 4 and rgb0.shape[1] == 3 and rgb1.shape == rgb0.shape,
               f"rgb0/rgb1 must be (B, 3, H, W), got {tuple(rgb0.shape)}, {tuple(rgb1.shape)}")
        b, _, h, w = rgb0.shape
        _check(h % m == 0 and w % m == 0, f"H and W must be multiples of {m}, got {h}x{w}")
        for name, t, c in (("inv_depth0", inv_depth0, 1), ("valid0", valid0, 1), ("flow", flow, 2)):
            _check(tuple(t.shape) == (b, c, h, w), f"{name} must be ({b}, {c}, {h}, {w}), got {tuple(t.shape)}")
        x = self.make_inputs(rgb0, rgb1, inv_depth0, valid0, flow, intrinsics, fitter, residual)
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        feat = skips[-1]
        for k in range(self.config.levels - 1, -1, -1):
            feat = F.interpolate(feat, size=skips[k].shape[-2:], mode="bilinear", align_corners=False)
            feat = self.up[k](torch.cat([feat, skips[k]], dim=1))
        return F.interpolate(self.head(feat), size=(h, w), mode="bilinear", align_corners=False)


class CeMNet2(nn.Module):
    """Net_OF + Net_SEG + the two-layer ``MF†`` fit.

    Args:
        flownet: Net_OF hyper-parameters; segnet: Net_SEG hyper-parameters.
    """

    def __init__(self, flownet: FlowNetConfig | None = None, segnet: SegNetConfig | None = None) -> None:
        super().__init__()
        self.flownet = FlowNet(flownet)
        self.segnet = SegNet(segnet)

    def forward(self, rgb0: Tensor, rgb1: Tensor, inv_depth0: Tensor, inv_depth1: Tensor, valid0: Tensor,
                intrinsics: Tensor, tau: float = 1.0, noise: bool | None = None, detach_seg: bool = False
                ) -> dict[str, Tensor | list[Tensor]]:
        """Flow, segmentation and both layers' motions.

        Args:
            rgb0, rgb1: (B, 3, H, W) in [0, 1]; inv_depth0, inv_depth1: (B, 1, H, W) 1/metres;
            valid0: (B, 1, H, W) 0/1; intrinsics: (B, 4) pixels.
            tau: Gumbel-softmax temperature; noise: Gumbel sampling (default: in training mode only).
            detach_seg: the layer fits and the composite use the segmentation without its gradient (the
                warp losses then train only Net_OF; Net_SEG learns from its own terms).

        Returns:
            ``flows`` (list, Net_OF's scales), ``flow`` (B, 2, H, W) px, ``logits`` (B, 2, H, W), ``seg``
            (B, 2, H, W) one-hot (straight-through), ``twist_static`` / ``twist_dynamic`` (B, 6),
            ``composite`` (B, 2, H, W) px, ``residual`` (B, 2, H, W) px (of the robust single-motion fit).
        """
        flows = self.flownet(rgb0, rgb1, inv_depth0, inv_depth1)
        flow = flows[0]
        fitter = LayerFitter(inv_depth0, intrinsics, valid0.to(flow.dtype))
        _, residual = robust_single_fit(inv_depth0, flow.detach(), valid0.to(flow.dtype), intrinsics, fitter=fitter)
        logits = self.segnet(rgb0, rgb1, inv_depth0, valid0, flow, intrinsics, fitter, residual)
        seg = gumbel_softmax_st(logits, tau=tau, noise=self.training if noise is None else noise)
        seg_fit = seg.detach() if detach_seg else seg
        twist_s, twist_d, composite = two_layer_fit(inv_depth0, flow, seg_fit, valid0, intrinsics, fitter=fitter)
        return {"flows": flows, "flow": flow, "logits": logits, "seg": seg, "twist_static": twist_s,
                "twist_dynamic": twist_d, "composite": composite, "residual": residual}
