"""Net_OF: a small fully convolutional encoder/decoder predicting multi-scale optical flow from two RGB(-D) frames.

This is the CeMNet paper's flow network (Section 3): an encoder/decoder with skip connections whose flow is
later projected onto the ego-motion subspace with ``MF†`` (`cemslam.frontend.motion_field.fit_twist`).

Design (sized for real-time CPU inference):

* **Early fusion, no correlation layer.** The two frames (and, with ``use_depth``, their inverse depths) are
  concatenated on the channel axis and encoded once (FlowNetS style). A siamese encoder plus a cost volume
  would double the encoder cost and add a correlation op that is slow in eager PyTorch on CPU; with the
  displacements of hand-held RGB-D odometry (a few to a few tens of pixels at 320x240) the coarse levels'
  receptive field covers the motion, and the network stays well inside the CPU budget below.
* **Encoder**: a full-resolution 3x3 stem with few channels (``base_channels // 2``), then ``levels``
  stride-2 3x3 convolutions, each followed by a residual depthwise-separable block (two extra blocks at the
  coarsest level for context). Channels: ``base_channels * 2**(k-1)`` at level ``k >= 1``, capped at
  ``8 * base_channels``.
* **Decoder** (U-Net): from the coarsest level up, bilinearly upsample the decoder features and the flow
  logits, concatenate with the encoder skip, fuse with a 1x1 convolution and a residual separable block, and
  predict a *residual* of the flow logits with a 3x3 head.
* **Units and bound** (``max_displacement_px``): every level carries scale-free flow logits ``z_k``, refined
  coarse-to-fine as ``z_k = up2(z_{k+1}) + delta_k``; the flow in pixels of level ``k`` is
  ``flow_k = (max_displacement_px / 2**k) * tanh(z_k)``. So each flow component at full resolution is
  bounded by ``max_displacement_px`` (strictly, ``|flow_0| < max_displacement_px``), and because the logits
  are shared across scales, a spatially constant motion gives exactly ``flow_0 = 2**k * flow_k`` at every
  level (the unit consistency the tests check).
* **Confidence** (optional): ``sigmoid`` of a 1x1 conv on the full-resolution decoder features, in (0, 1),
  usable as the ``w`` of ``MF†``.

Flow convention (as `cemslam.frontend.flow_classical`): channel 0 is ``u`` (x, right), channel 1 is ``v``
(y, down); pixel ``p`` of ``rgb0`` moves to ``p + flow[p]`` in ``rgb1``.

Speed (about 30 fps at 320x256 on two CPU cores; training ~35-55 pairs/s at 160x128): docs/tuning/speed.md.

Pad 320x240 frames to 320x256 with `pad_to_multiple` (replicate padding at the bottom/right) and crop the
flows back with ``flow[..., :240, :320]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cemslam.validation import Range, validate


@dataclass
class FlowNetConfig:
    """Net_OF hyper-parameters."""

    base_channels: Annotated[int, Range(ge=2)] = 16
    """Channels at the first downsampled level (the full-resolution stem has half of this)."""
    levels: Annotated[int, Range(ge=1, le=8)] = 4
    """Number of stride-2 encoder downsamplings; the output has ``levels + 1`` scales; H, W must be
    divisible by ``2**levels``."""
    use_depth: bool = False
    """Add the two inverse-depth maps (1/m, 0 where invalid) as input channels."""
    max_displacement_px: Annotated[float, Range(gt=0)] = 64.0
    """Bound on each flow component at full resolution (pixels): ``flow_0 = max_displacement_px * tanh(z)``
    (``max_displacement_px / 2**k`` at level ``k``)."""

    def __post_init__(self) -> None:
        validate(self)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters (``requires_grad``) of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def pad_to_multiple(x: Tensor, multiple: int) -> Tensor:
    """Replicate-pad a (B, C, H, W) tensor at the bottom and right so that H and W are multiples of ``multiple``.

    Args:
        x: (B, C, H, W).
        multiple: e.g. ``2**levels``.

    Returns:
        (B, C, H', W') with ``H' = ceil(H / multiple) * multiple`` (same for W); the original is ``[..., :H, :W]``.
    """
    if x.ndim != 4:
        raise ValueError(f"expected a (B, C, H, W) tensor, got shape {tuple(x.shape)}")
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return x
    return F.pad(x, (0, pw, 0, ph), mode="replicate")


def _act() -> nn.Module:
    return nn.LeakyReLU(0.1)


def _conv(c_in: int, c_out: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride=stride, padding=k // 2), _act())


class _SepRes(nn.Module):
    """Residual depthwise-separable block: ``x + pw(act(dw(x)))`` then the activation; keeps shape."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.dw = nn.Conv2d(c, c, 3, padding=1, groups=c)
        self.pw = nn.Conv2d(c, c, 1)
        self.act = _act()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(x + self.pw(self.act(self.dw(x))))


def _up2(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


def _check_inputs(
    rgb0: Tensor, rgb1: Tensor, inv_depth0: Tensor | None, inv_depth1: Tensor | None, use_depth: bool, multiple: int
) -> None:
    """Shared input validation of `FlowNet` and `cemslam.frontend.pose_net.PoseNet` (raises ValueError)."""
    for name, t in (("rgb0", rgb0), ("rgb1", rgb1)):
        if not isinstance(t, Tensor) or t.ndim != 4 or t.shape[1] != 3:
            raise ValueError(f"{name} must be a (B, 3, H, W) tensor, got {tuple(getattr(t, 'shape', ()))}")
        if not t.is_floating_point():
            raise ValueError(f"{name} must be a float tensor in [0, 1], got dtype {t.dtype}")
    if rgb0.shape != rgb1.shape:
        raise ValueError(f"rgb0 and rgb1 shapes differ: {tuple(rgb0.shape)} vs {tuple(rgb1.shape)}")
    b, _, h, w = rgb0.shape
    if h % multiple or w % multiple or h == 0 or w == 0:
        raise ValueError(f"H and W must be positive multiples of {multiple}, got H={h}, W={w} (see pad_to_multiple)")
    if use_depth:
        for name, t in (("inv_depth0", inv_depth0), ("inv_depth1", inv_depth1)):
            if t is None:
                raise ValueError(f"use_depth=True needs {name}")
            if not isinstance(t, Tensor) or tuple(t.shape) != (b, 1, h, w):
                raise ValueError(f"{name} must be ({b}, 1, {h}, {w}), got {tuple(getattr(t, 'shape', ()))}")
            if not t.is_floating_point():
                raise ValueError(f"{name} must be a float tensor (1/m), got dtype {t.dtype}")


def _stack_inputs(
    rgb0: Tensor, rgb1: Tensor, inv_depth0: Tensor | None, inv_depth1: Tensor | None, use_depth: bool
) -> Tensor:
    """(B, 6 or 8, H, W): centred RGB of both frames, then (with depth) both inverse depths."""
    parts = [rgb0 - 0.5, rgb1 - 0.5]
    if use_depth:
        assert inv_depth0 is not None and inv_depth1 is not None
        parts += [inv_depth0.to(rgb0.dtype), inv_depth1.to(rgb0.dtype)]
    return torch.cat(parts, dim=1)


class FlowNet(nn.Module):
    """Net_OF: multi-scale optical flow (and optional confidence) from two RGB(-D) frames.

    See the module docstring for the architecture, the units and the measured speed.

    Args:
        config: hyper-parameters; defaults to `FlowNetConfig()`.
    """

    def __init__(self, config: FlowNetConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else FlowNetConfig()
        L, base = config.levels, config.base_channels
        self.in_channels = 8 if config.use_depth else 6
        ch = [max(base // 2, 4)] + [min(base * 2 ** (k - 1), 8 * base) for k in range(1, L + 1)]
        self.channels = tuple(ch)

        self.stem = _conv(self.in_channels, ch[0])
        self.down = nn.ModuleList(
            nn.Sequential(_conv(ch[k - 1], ch[k], stride=2), _SepRes(ch[k])) for k in range(1, L + 1)
        )
        self.context = nn.Sequential(_SepRes(ch[L]), _SepRes(ch[L]))
        # Decoder level k (k = L-1 .. 0) fuses up(dec_{k+1}) (ch[k+1]) + skip (ch[k]) + up(z_{k+1}) (2).
        self.fuse = nn.ModuleList(
            nn.Sequential(_conv(ch[k + 1] + ch[k] + 2, ch[k], k=1), _SepRes(ch[k])) for k in range(L)
        )
        # heads[k] predicts the logit residual at level k (heads[L]: the coarsest logits themselves).
        self.heads = nn.ModuleList(nn.Conv2d(ch[k], 2, 3, padding=1) for k in range(L + 1))
        self.confidence_head = nn.Conv2d(ch[0], 1, 1)
        for head in self.heads:
            nn.init.normal_(head.weight, std=1e-3)
            nn.init.zeros_(head.bias)

    def forward(
        self,
        rgb0: Tensor,
        rgb1: Tensor,
        inv_depth0: Tensor | None = None,
        inv_depth1: Tensor | None = None,
        return_confidence: bool = False,
    ) -> list[Tensor] | tuple[list[Tensor], Tensor]:
        """Predict the flow from ``rgb0`` to ``rgb1`` at ``levels + 1`` scales.

        Args:
            rgb0, rgb1: (B, 3, H, W) float in [0, 1]; H, W divisible by ``2**levels``.
            inv_depth0, inv_depth1: (B, 1, H, W) inverse depth, 1/m (0 where invalid); required when
                ``use_depth``, ignored otherwise.
            return_confidence: also return the per-pixel confidence.

        Returns:
            flows: list of ``levels + 1`` tensors; ``flows[k]`` is (B, 2, H/2^k, W/2^k) in pixels of that
            scale (``flows[0]``: full resolution, ``|flow| < max_displacement_px``).
            With ``return_confidence``: ``(flows, confidence)``, confidence (B, 1, H, W) in (0, 1).

        Raises:
            ValueError: on bad shapes, channel counts, dtypes, a missing depth with ``use_depth``, or H, W
                not divisible by ``2**levels``.
        """
        cfg = self.config
        L = cfg.levels
        _check_inputs(rgb0, rgb1, inv_depth0, inv_depth1, cfg.use_depth, 2**L)
        x = _stack_inputs(rgb0, rgb1, inv_depth0, inv_depth1, cfg.use_depth)

        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        feat = self.context(skips[L])
        z = self.heads[L](feat)
        logits = [z]
        for k in range(L - 1, -1, -1):
            z_up = _up2(z)
            feat = self.fuse[k](torch.cat([_up2(feat), skips[k], z_up], dim=1))
            z = z_up + self.heads[k](feat)
            logits.append(z)
        logits.reverse()
        flows = [(cfg.max_displacement_px / 2**k) * torch.tanh(zk) for k, zk in enumerate(logits)]
        if return_confidence:
            return flows, torch.sigmoid(self.confidence_head(feat))
        return flows
