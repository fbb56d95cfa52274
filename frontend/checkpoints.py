"""Loading the inference checkpoints of the learned networks (Net_OF, CeMNet^2, DepthNet) with clear errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from cemslam.errors import ConfigError


def load_inference_checkpoint(path: Path, model: str, what: str, device: str = "cpu",
                              made_by: str = "cemslam train") -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a checkpoint written by ``cemslam train`` / ``train-depth`` (or exported from one).

    Args:
        path: the checkpoint file.
        model: the ``config["model"]`` it must have (``cemnet``, ``cemnet2``, ``depthnet``).
        what: how the checkpoint is named in error messages, e.g. ``"CeMNet"``.
        device: torch device to map the tensors to.
        made_by: the command that writes such checkpoints (named in the error message).

    Returns:
        ``(state, config)``: the whole checkpoint and its ``config`` entry.

    Raises:
        ConfigError: the file is missing, unreadable, or holds another kind of model.
    """
    if not path.is_file():
        raise ConfigError(f"{path}: {what} checkpoint not found")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 (any unpickling problem means: not a checkpoint)
        raise ConfigError(f"{path}: cannot read checkpoint ({e.__class__.__name__})") from None
    cfg = state.get("config", {}) if isinstance(state, dict) else {}
    if cfg.get("model") != model or "model" not in state:
        raise ConfigError(f"{path}: not a {what} ({model}) checkpoint (made by {made_by})")
    return state, cfg
