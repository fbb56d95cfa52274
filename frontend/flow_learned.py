"""Learned flow source: Net_OF (`cemslam.frontend.flow_net.FlowNet`) loaded from a training checkpoint."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from cemslam.errors import ConfigError
from cemslam.frontend.flow_net import FlowNet, FlowNetConfig

log = logging.getLogger(__name__)

BUNDLED_CHECKPOINT = Path(__file__).resolve().parent / "models" / "cemnet_flow.pt"
"""The checkpoint shipped inside the package (see README: how it was trained)."""


class LearnedFlow:
    """Dense flow from a trained Net_OF.

    The network runs at its training resolution (stored in the checkpoint); inputs are resized to it and
    the flow is resized back and rescaled to pixels of the input.

    Args:
        checkpoint: a file written by ``cemslam train`` (``checkpoint_last.pt``) or exported from one;
            None means the bundled checkpoint.
        device: torch device.

    Raises:
        ConfigError: the checkpoint is missing or is not a CeMNet flow checkpoint.
    """

    def __init__(self, checkpoint: Path | str | None = None, device: str = "cpu") -> None:
        path = Path(checkpoint) if checkpoint else BUNDLED_CHECKPOINT
        if not path.is_file():
            raise ConfigError(f"{path}: CeMNet checkpoint not found")
        try:
            state = torch.load(path, map_location=device, weights_only=True)
        except Exception as e:  # noqa: BLE001 (any unpickling problem means: not a checkpoint)
            raise ConfigError(f"{path}: cannot read checkpoint ({e.__class__.__name__})") from None
        cfg = state.get("config", {}) if isinstance(state, dict) else {}
        if cfg.get("model") != "cemnet" or "model" not in state:
            raise ConfigError(f"{path}: not a CeMNet (flow network) checkpoint")
        self.net = FlowNet(FlowNetConfig(**cfg["flownet"]))
        self.net.load_state_dict(state["model"])
        self.net.eval().to(device)
        self.width, self.height = int(cfg["width"]), int(cfg["height"])
        self.device = device
        self.path = path
        log.info("loaded Net_OF from %s (%dx%d, step %s)", path, self.width, self.height, state.get("step"))

    def _tensor(self, rgb: np.ndarray) -> torch.Tensor:
        small = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(small).permute(2, 0, 1)[None].float().div_(255.0).to(self.device)

    @torch.no_grad()
    def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> np.ndarray:
        """Flow from ``rgb0`` to ``rgb1``.

        Args:
            rgb0, rgb1: (H, W, 3) uint8 RGB images of one size.

        Returns:
            flow: (H, W, 2) float32 pixels of the input, ``(u, v)``.
        """
        if rgb0.ndim != 3 or rgb0.shape[2] != 3 or rgb0.shape != rgb1.shape or rgb0.dtype != np.uint8:
            raise ValueError(f"expected two (H, W, 3) uint8 images of one size, got {rgb0.shape}, {rgb1.shape}")
        h, w = rgb0.shape[:2]
        flow = self.net(self._tensor(rgb0), self._tensor(rgb1))[0][0].permute(1, 2, 0).cpu().numpy()
        flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
        flow[..., 0] *= w / self.width
        flow[..., 1] *= h / self.height
        return flow.astype(np.float32)
