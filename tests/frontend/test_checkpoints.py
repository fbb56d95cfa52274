"""Tests for cemslam.frontend.checkpoints: which network a checkpoint records, and the errors on loading one."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cemslam.errors import ConfigError
from cemslam.frontend.checkpoints import checkpoint_network, load_inference_checkpoint


def test_checkpoint_network_reads_network_or_the_older_model_entry() -> None:
    assert checkpoint_network({"network": "cemnet2"}) == "cemnet2"
    assert checkpoint_network({"model": "depthnet"}) == "depthnet"  # (written before the setting was renamed)
    assert checkpoint_network({}) is None and checkpoint_network(None) is None


def test_load_inference_checkpoint_accepts_both_spellings_and_refuses_another_network(tmp_path: Path) -> None:
    for i, config in enumerate(({"network": "cemnet"}, {"model": "cemnet"})):
        path = tmp_path / f"c{i}.pt"
        torch.save({"model": {}, "config": config}, path)
        assert load_inference_checkpoint(path, "cemnet", "CeMNet")[1] == config
    with pytest.raises(ConfigError, match=r"not a depth network \(depthnet\) checkpoint"):
        load_inference_checkpoint(tmp_path / "c0.pt", "depthnet", "depth network")
