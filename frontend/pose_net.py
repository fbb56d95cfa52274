"""Net_POSE: the CeMNet paper's direct-regression baseline (Section 3), two RGB(-D) frames -> a 6-DoF twist.

A CNN encoder (stride-2 3x3 convolutions, each followed by a residual depthwise-separable block) over the
channel-concatenated frames, global average pooling, and fully connected layers regressing the twist.

Twist convention (the same as `cemslam.frontend.motion_field`): the output ``[v, omega]`` (metres, radians)
is the motion of *scene points* from the reference frame (``rgb0``) into the current camera frame
(``rgb1``), i.e. ``cemslam.geometry.lie.se3_exp(twist) ≈ T_cur_ref``; the camera's own motion ``T_ref_cur`` is its
inverse (``cemslam.geometry.lie.se3_inv``). The raw outputs are multiplied by ``translation_scale`` /
``rotation_scale`` so that the initial predictions are small (a few millimetres / milliradians).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import torch
from torch import Tensor, nn

from cemslam.frontend.flow_net import _check_inputs, _conv, _SepRes, _stack_inputs
from cemslam.validation import Range, validate


@dataclass
class PoseNetConfig:
    """Net_POSE hyper-parameters."""

    base_channels: Annotated[int, Range(ge=1)] = 16
    """Channels after the first downsampling; doubled at each level, capped at ``16 * base_channels``."""
    use_depth: bool = True
    """Add the two inverse-depth maps (1/m, 0 where invalid) as input channels."""
    translation_scale: Annotated[float, Range(gt=0)] = 0.01
    """Multiplier on the three raw translation outputs, metres."""
    rotation_scale: Annotated[float, Range(gt=0)] = 0.01
    """Multiplier on the three raw rotation outputs, radians."""
    levels: Annotated[int, Range(ge=1, le=8)] = 5
    """Number of stride-2 encoder levels; H and W must be at least ``2**levels``."""
    hidden: Annotated[int, Range(ge=1)] = 128
    """Width of the hidden fully connected layer."""

    def __post_init__(self) -> None:
        validate(self)


class PoseNet(nn.Module):
    """Net_POSE: direct twist regression from two RGB(-D) frames.

    Args:
        config: hyper-parameters; defaults to `PoseNetConfig()`.
    """

    def __init__(self, config: PoseNetConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else PoseNetConfig()
        base = config.base_channels
        self.in_channels = 8 if config.use_depth else 6
        ch = [self.in_channels] + [min(base * 2**k, 16 * base) for k in range(config.levels)]
        self.encoder = nn.Sequential(
            *(nn.Sequential(_conv(ch[k], ch[k + 1], stride=2), _SepRes(ch[k + 1])) for k in range(config.levels))
        )
        self.fc = nn.Sequential(nn.Linear(ch[-1], config.hidden), nn.LeakyReLU(0.1), nn.Linear(config.hidden, 6))
        scale = [config.translation_scale] * 3 + [config.rotation_scale] * 3
        self.register_buffer("output_scale", torch.tensor(scale, dtype=torch.float32), persistent=False)

    def forward(
        self, rgb0: Tensor, rgb1: Tensor, inv_depth0: Tensor | None = None, inv_depth1: Tensor | None = None
    ) -> Tensor:
        """Regress the twist of ``T_cur_ref`` (reference ``rgb0``, current ``rgb1``).

        Args:
            rgb0, rgb1: (B, 3, H, W) float in [0, 1], ``H, W >= 2**levels`` (any size, global pooling).
            inv_depth0, inv_depth1: (B, 1, H, W) inverse depth, 1/m (0 where invalid); required when
                ``use_depth``, ignored otherwise.

        Returns:
            (B, 6) twist ``[v, omega]`` (metres, radians) with ``cemslam.geometry.lie.se3_exp(twist) ≈ T_cur_ref``.

        Raises:
            ValueError: on bad shapes, channel counts, dtypes, images smaller than ``2**levels`` or a missing
                depth with ``use_depth``.
        """
        cfg = self.config
        _check_inputs(rgb0, rgb1, inv_depth0, inv_depth1, cfg.use_depth, 1)
        h, w = rgb0.shape[-2:]
        if h < 2**cfg.levels or w < 2**cfg.levels:
            raise ValueError(f"H and W must be >= {2**cfg.levels}, got H={h}, W={w}")
        x = _stack_inputs(rgb0, rgb1, inv_depth0, inv_depth1, cfg.use_depth)
        feat = self.encoder(x).mean(dim=(2, 3))
        return self.fc(feat) * self.output_scale.to(feat.dtype)
