"""A compact monocular depth network (encoder/decoder), the depth source of the RGB-only mode.

The paper's CeMNet(RGB) takes its depth from a pretrained monocular network (Laina et al.); hub weights cannot
be downloaded here, so the project trains this small network on its own data (``cemslam train-depth``,
supervised by sensor depth, `cemslam.train.depth_losses`).

Design (sized for CPU inference at >= 30 fps on one thread at 160x128):

* **Encoder**: ``levels`` stride-2 3x3 convolutions (BatchNorm, ReLU), each followed by a residual
  3x3 block; channels ``base_channels * 2**k`` capped at ``max_channels``. The coarsest level has
  1/``2**levels`` of the input size, so height and width must be divisible by ``2**levels``.
* **Decoder** (U-Net): bilinear upsampling, concatenation with the encoder skip, a 3x3 fusion convolution,
  up to half resolution; a 3x3 head predicts **log depth** (metres), bilinearly upsampled to the input size.
* **Output**: ``depth = exp(clamp(log_depth, log(depth_min_m), log(depth_max_m)))`` in metres, (B, 1, H, W);
  `DepthNet.forward` returns log depth, `DepthNet.depth` metres.

Input: (B, 3, H, W) RGB in [0, 1] (centred internally).

Speed (about 17 ms per 160x128 frame on one CPU thread): docs/tuning/speed.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cemslam.validation import Range, validate


@dataclass
class DepthNetConfig:
    """DepthNet hyper-parameters."""

    RENAMED_KEYS: ClassVar[dict[str, str]] = {"min_depth_m": "depth_min_m", "max_depth_m": "depth_max_m"}
    """Old key -> new key (`cemslam.renamed_keys`; also read from checkpoints written before the rename)."""

    base_channels: Annotated[int, Range(ge=1)] = 16
    """Channels of the first (half-resolution) level."""
    max_channels: int = 96
    """Cap on the channels of the deeper levels."""
    levels: Annotated[int, Range(ge=2, le=7)] = 5
    """Number of stride-2 encoder levels (input sides must be divisible by ``2**levels``)."""
    depth_min_m: Annotated[float, Range(gt=0)] = 0.1
    """Smallest depth the network can output, metres."""
    depth_max_m: float = 10.0
    """Largest depth the network can output, metres."""
    init_depth_m: float = 2.0
    """Depth the untrained network predicts everywhere (bias of the head), metres."""

    def __post_init__(self) -> None:
        validate(self)
        if self.max_channels < self.base_channels:
            raise ValueError(f"max_channels must be >= base_channels ({self.base_channels}), got {self.max_channels}")
        if not self.depth_min_m < self.init_depth_m < self.depth_max_m:
            raise ValueError("need 0 < depth_min_m < init_depth_m < depth_max_m, got "
                             f"{self.depth_min_m}, {self.init_depth_m}, {self.depth_max_m}")


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _ResBlock(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
                                  nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(x + self.body(x))


class DepthNet(nn.Module):
    """Monocular metric depth from one RGB image (see the module docstring)."""

    def __init__(self, config: DepthNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or DepthNetConfig()
        chans = [min(cfg.base_channels * 2**k, cfg.max_channels) for k in range(cfg.levels)]
        self.chans = chans
        enc = []
        cin = 3
        for c in chans:
            enc.append(nn.Sequential(_conv(cin, c, 2), _ResBlock(c)))
            cin = c
        self.encoder = nn.ModuleList(enc)
        # Decoder from level L-1 (coarsest) up to level 0 (half resolution).
        dec = []
        for k in range(cfg.levels - 2, -1, -1):
            dec.append(_conv(chans[k + 1] + chans[k], chans[k]))
        self.decoder = nn.ModuleList(dec)
        self.head = nn.Conv2d(chans[0], 1, 3, 1, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.constant_(self.head.bias, math.log(cfg.init_depth_m))

    @property
    def multiple(self) -> int:
        """Input height and width must be divisible by this."""
        return 2**self.config.levels

    def forward(self, rgb: Tensor) -> Tensor:
        """Log depth.

        Args:
            rgb: (B, 3, H, W) float in [0, 1]; H and W divisible by `multiple`.

        Returns:
            (B, 1, H, W) natural log of the depth in metres, clamped to ``[log depth_min_m, log depth_max_m]``.
        """
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
        h, w = rgb.shape[-2:]
        if h % self.multiple or w % self.multiple:
            raise ValueError(f"height and width must be divisible by {self.multiple}, got {h}x{w}")
        x = rgb - 0.5
        skips = []
        for block in self.encoder:
            x = block(x)
            skips.append(x)
        x = skips[-1]
        for k, fuse in zip(range(len(skips) - 2, -1, -1), self.decoder, strict=True):
            x = F.interpolate(x, size=skips[k].shape[-2:], mode="bilinear", align_corners=False)
            x = fuse(torch.cat([x, skips[k]], dim=1))
        log_d = F.interpolate(self.head(x), size=(h, w), mode="bilinear", align_corners=False)
        cfg = self.config
        return log_d.clamp(math.log(cfg.depth_min_m), math.log(cfg.depth_max_m))

    def depth(self, rgb: Tensor) -> Tensor:
        """(B, 1, H, W) depth in metres for (B, 3, H, W) RGB in [0, 1] (see `forward`)."""
        return self.forward(rgb).exp()
