"""Depth-network training on the bundled synthetic sample at a tiny resolution (64x48, batch 2, a few steps)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from cemslam.cli import main
from cemslam.errors import ConfigError
from cemslam.frontend.depth_predictor import DepthPredictor
from cemslam.train.depth import (
    DepthFrameDataset,
    DepthTrainConfig,
    export_depth_checkpoint,
    learning_rate,
    load_depth_train_config,
    train_depth,
)

TINY = ["width=64", "height=48", "batch_size=2", "torch_threads=1", "val_every=2", "ckpt_every=0",
        "train_range=[0, 12]", "val_range=[50, 54]", 'range_unit="frame"', "net.levels=4", "net.base_channels=4",
        "net.max_channels=8"]


def _cfg(*extra: str) -> DepthTrainConfig:
    return load_depth_train_config(None, TINY + list(extra))


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="multiples"):
        _cfg("width=60")
    with pytest.raises(ConfigError, match="overlap"):
        _cfg("val_range=[10, 20]")
    with pytest.raises(ConfigError, match="unknown config key"):
        _cfg("loss.nope=1")
    c = _cfg("steps=10", "lr=0.01", "lr_final_fraction=0.1")
    assert learning_rate(c, 0) == pytest.approx(0.01) and learning_rate(c, 10) == pytest.approx(0.001)


def test_dataset_keeps_frames_in_range_at_training_resolution(sample_dir: Path) -> None:
    ds = DepthFrameDataset([sample_dir], 64, 48, [0, 12], "frame")
    assert len(ds) == 12 and ds.rgb.shape == (12, 48, 64, 3) and ds.depth.shape == (12, 48, 64)
    assert ds.index[:, 1].tolist() == list(range(12))
    rgb, depth = ds.batch([0, 3])
    assert rgb.shape == (2, 3, 48, 64) and depth.shape == (2, 1, 48, 64)
    assert 0.0 <= float(rgb.min()) and float(rgb.max()) <= 1.0 and float(depth.max()) > 0.5


def test_train_writes_outputs(sample_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    res = train_depth([sample_dir], run, _cfg("steps=6", "lr=0.005"), progress=False)
    assert res["step"] == 6 and res["n_train_frames"] == 12 and res["n_val_frames"] == 4
    for name in ("checkpoint_last.pt", "depth_net.pt", "metrics.csv", "curves.png", "config.toml"):
        assert (run / name).is_file(), name
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == list(range(1, 7))
    assert rows[1]["val_abs_rel"] != "" and rows[0]["val_abs_rel"] == ""
    assert {"abs_rel", "rmse_m", "delta1"} <= set(res["val"])
    # The exported checkpoint is float16 and loads into the predictor at the training resolution.
    pred = DepthPredictor(run / "depth_net.pt")
    assert (pred.width, pred.height, pred.step) == (64, 48, 6)
    assert pred(np.zeros((96, 128, 3), np.uint8)).shape == (96, 128)
    state = torch.load(run / "depth_net.pt", weights_only=True)
    assert state["model"]["head.weight"].dtype == torch.float16


def test_resume_continues_exactly(sample_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cemslam.train.depth as td

    full, part = tmp_path / "full", tmp_path / "part"
    cfg = _cfg("steps=4", "ckpt_every=2")
    train_depth([sample_dir], full, cfg, progress=False)
    calls = {"n": 0}
    real = td.depth_losses

    def interrupted(*args: object, **kwargs: object) -> dict[str, torch.Tensor]:
        calls["n"] += 1
        if calls["n"] == 4:  # killed during step 4, after the checkpoint of step 2
            raise KeyboardInterrupt
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(td, "depth_losses", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_depth([sample_dir], part, cfg, progress=False)
    monkeypatch.setattr(td, "depth_losses", real)
    assert torch.load(part / "checkpoint_last.pt", weights_only=False)["step"] == 2
    res = train_depth([sample_dir], part, cfg, resume=True, progress=False)
    assert res["step"] == 4
    a = torch.load(full / "checkpoint_last.pt", weights_only=False)["model"]
    b = torch.load(part / "checkpoint_last.pt", weights_only=False)["model"]
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=1e-6), k
    with (part / "metrics.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]


def test_resume_without_checkpoint_and_bad_export(sample_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no checkpoint"):
        train_depth([sample_dir], tmp_path / "none", _cfg("steps=1"), resume=True, progress=False)
    torch.save({"model": {}, "config": {"model": "cemnet"}}, tmp_path / "flow.pt")
    with pytest.raises(ConfigError, match="not a depth network"):
        export_depth_checkpoint(tmp_path / "flow.pt", tmp_path / "out.pt")


def test_cli_train_depth(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["train-depth", str(sample_dir), "--out", str(tmp_path / "run"), "--steps", "2", "-q"]
    for item in TINY:
        args += ["--set", item]
    assert main(args) == 0
    assert "trained depthnet to step 2" in capsys.readouterr().out
    assert main(args + ["--set", "nope=1"]) == 1
    assert "unknown config key" in capsys.readouterr().err


@pytest.mark.parametrize(("extra", "message"), [
    ("network=\"unet\"", r"network must be one of 'depthnet', got 'unet'$"),
    ("lr_final_fraction=0", r"lr_final_fraction must be in \(0, 1\], got 0\.0$"),
    ("weight_decay=-1e-3", r"weight_decay must be >= 0, got -0\.001$"),
    ("contrast=1.0", r"contrast must be in \[0, 1\), got 1\.0$"),
    ("device=\"tpu\"", r"device must be one of 'auto', 'cpu', 'cuda', got 'tpu'$"),
    ("train_range=[5, 5]", r"train_range must be \[start, end\) with 0 <= start < end"),
])
def test_config_messages(extra: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        _cfg(extra)
