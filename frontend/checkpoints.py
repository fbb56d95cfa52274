"""Loading the inference checkpoints of the learned networks (Net_OF, CeMNet^2, DepthNet) with clear errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from cemslam.errors import ConfigError


def checkpoint_network(config: Any) -> str | None:
    """The network a checkpoint's recorded ``config`` is of (``cemnet``, ``cemnet2``, ``posenet``, ``depthnet``):
    its ``network`` entry, or ``model`` in checkpoints written before that setting was renamed; None when neither."""
    if not isinstance(config, dict):
        return None
    found = config.get("network", config.get("model"))
    return found if isinstance(found, str) else None


def load_inference_checkpoint(path: Path, network: str, what: str, device: str = "cpu",
                              made_by: str = "cemslam train") -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a checkpoint written by ``cemslam train`` / ``train-depth`` (or exported from one).

    Args:
        path: the checkpoint file.
        network: the network its config must record (`checkpoint_network`: ``cemnet``, ``cemnet2``, ``depthnet``).
        what: how the checkpoint is named in error messages, e.g. ``"CeMNet"``.
        device: torch device to map the tensors to.
        made_by: the command that writes such checkpoints (named in the error message).

    Returns:
        ``(state, config)``: the whole checkpoint and its ``config`` entry.

    Raises:
        ConfigError: the file is missing, unreadable, or holds another network.
    """
    if not path.is_file():
        raise ConfigError(f"{path}: {what} checkpoint not found")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 (any unpickling problem means: not a checkpoint)
        raise ConfigError(f"{path}: cannot read checkpoint ({e.__class__.__name__})") from None
    cfg = state.get("config", {}) if isinstance(state, dict) else {}
    if checkpoint_network(cfg) != network or "model" not in state:
        raise ConfigError(f"{path}: not a {what} ({network}) checkpoint (made by {made_by})")
    return state, cfg
