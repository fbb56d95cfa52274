"""Monocular depth for the RGB-only mode: a trained `DepthNet` applied to full-resolution colour images."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from cemslam.frontend.checkpoints import load_inference_checkpoint
from cemslam.frontend.depth_net import DepthNet, DepthNetConfig
from cemslam.renamed_keys import move_renamed, renamed_keys

log = logging.getLogger(__name__)

BUNDLED_DEPTH_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "depth_net.pt"
"""The depth checkpoint shipped inside the package (how it was trained: docs/rgb_only.md)."""


class DepthPredictor:
    """Metric depth from one RGB image with a trained `DepthNet`.

    The network runs at its training resolution (stored in the checkpoint); the image is resized to it
    (area) and the depth is resized back (bilinear) to the input size.

    Args:
        checkpoint: ``depth_net.pt`` or ``checkpoint_last.pt`` written by ``cemslam train-depth``; None or
            empty: the bundled checkpoint.
        device: torch device.

    Raises:
        ConfigError: the checkpoint is missing or is not a depth network checkpoint.
    """

    def __init__(self, checkpoint: Path | str | None = None, device: str = "cpu") -> None:
        path = Path(checkpoint) if checkpoint else BUNDLED_DEPTH_CHECKPOINT
        state, cfg = load_inference_checkpoint(path, "depthnet", "depth network", device, made_by="cemslam train-depth")
        net_config = dict(cfg["net"])
        move_renamed(renamed_keys(DepthNetConfig), net_config, str(path))  # (a checkpoint from before a rename)
        self.net = DepthNet(DepthNetConfig(**net_config))
        self.net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()})
        self.net.eval().to(device)
        self.width, self.height = int(cfg["width"]), int(cfg["height"])
        self.device = device
        self.path = path
        self.step = int(state.get("step", -1))
        log.info("loaded depth network from %s (%dx%d, step %d)", path, self.width, self.height, self.step)

    @torch.no_grad()
    def predict_small(self, rgb: np.ndarray) -> np.ndarray:
        """Depth at the network's resolution.

        Args:
            rgb: (H, W, 3) uint8 RGB.

        Returns:
            (height, width) float32 metres (> 0 everywhere).
        """
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        interp = cv2.INTER_AREA if rgb.shape[1] > self.width else cv2.INTER_LINEAR
        small = cv2.resize(rgb, (self.width, self.height), interpolation=interp)
        x = torch.from_numpy(small).permute(2, 0, 1)[None].float().div_(255.0).to(self.device)
        return self.net.depth(x)[0, 0].cpu().numpy().astype(np.float32)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """Depth of ``rgb`` (H, W, 3) uint8 RGB as (H, W) float32 metres (> 0 everywhere)."""
        h, w = rgb.shape[:2]
        return cv2.resize(self.predict_small(rgb), (w, h), interpolation=cv2.INTER_LINEAR)
