"""Tests of the shared training-loop parts (`cemslam.train.loop`) on a tiny linear model."""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cemslam.errors import ConfigError
from cemslam.train.loop import (
    CHECKPOINT_NAME,
    TrainingRun,
    is_due,
    metric_series,
    plot_metric_curves,
    read_metrics,
    read_training_checkpoint,
    rng_states,
    save_inference_checkpoint,
    save_torch,
    select_device,
    set_rng_states,
    write_metrics,
)

COLUMNS = ("step", "loss", "val")


@dataclass
class TinyConfig:
    network: str = "tiny"
    steps: int = 6
    ckpt_every: int = 3
    lr: float = 0.1


def _model(seed: int = 0) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    return model, torch.optim.Adam(model.parameters(), lr=TinyConfig.lr)


def _no_plot(rows: list[dict[str, Any]], path: Path) -> None:
    path.write_bytes(b"")


def _run_tiny(out: Path, config: TinyConfig, resume: bool = False, stop_after: int | None = None) -> TrainingRun:
    """A loop whose batches come from the global torch / numpy / Python generators (so resume needs their states)."""
    model, optimizer = _model()
    run = TrainingRun(out, config, model, optimizer, COLUMNS, _no_plot, rng_states)
    step = 0
    if resume:
        step, rng = run.resume(torch.device("cpu"))
        set_rng_states(rng)
    else:
        torch.manual_seed(1)
        np.random.seed(1)
        random.seed(1)
    run.begin(step if resume else None)
    while step < config.steps:
        if stop_after is not None and step == stop_after:
            raise KeyboardInterrupt
        x = torch.randn(4, 3) + float(np.random.uniform()) + random.random()
        loss = model(x).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        step += 1
        last = step == config.steps
        run.record({"step": step, "loss": float(loss.detach()), **({"val": 2 * step} if last else {})})
        if is_due(step, config.ckpt_every, last):
            run.save(step)
    run.finish(step)
    return run


def test_is_due() -> None:
    assert [s for s in range(1, 8) if is_due(s, 3, s == 7)] == [3, 6, 7]
    assert [s for s in range(1, 8) if is_due(s, 0, s == 7)] == [7]


def test_select_device() -> None:
    assert select_device("cpu") == torch.device("cpu")
    assert select_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


def test_metrics_csv_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "metrics.csv"
    assert read_metrics(path) == []
    write_metrics(path, [{"step": 1, "loss": 0.5, "extra": 9}, {"step": 2, "val": "x"}], COLUMNS)
    assert path.read_bytes() == b"step,loss,val\r\n1,0.5,\r\n2,,x\r\n"
    assert read_metrics(path) == [{"step": "1", "loss": "0.5", "val": ""}, {"step": "2", "loss": "", "val": "x"}]
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.csv"]  # no temporary file left


def test_metric_series_skips_empty_and_non_finite() -> None:
    rows = [{"step": "1", "a": "0.5"}, {"step": "2", "a": ""}, {"step": "3", "a": "nan"}, {"step": "4", "a": "2"},
            {"step": "5"}]
    assert metric_series(rows, "a") == ([1.0, 4.0], [0.5, 2.0])


def test_rng_states_round_trip() -> None:
    states = rng_states()
    a = (torch.rand(3), np.random.uniform(size=3), random.random())
    set_rng_states(states)
    b = (torch.rand(3), np.random.uniform(size=3), random.random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    config = TinyConfig()
    model, optimizer = _model(seed=3)
    model(torch.ones(1, 3)).sum().backward()
    optimizer.step()
    run = TrainingRun(tmp_path, config, model, optimizer, COLUMNS, _no_plot, lambda: {"marker": 7})
    run.save_checkpoint(5)
    ckpt = torch.load(tmp_path / CHECKPOINT_NAME, weights_only=False)
    assert ckpt["step"] == 5 and ckpt["config"] == {"network": "tiny", "steps": 6, "ckpt_every": 3, "lr": 0.1}
    assert ckpt["rng"] == {"marker": 7}

    other, other_opt = _model(seed=4)
    assert not torch.equal(other.weight, model.weight)
    run2 = TrainingRun(tmp_path, config, other, other_opt, COLUMNS, _no_plot, lambda: None)
    assert run2.resume(torch.device("cpu")) == (5, {"marker": 7})
    for k, v in model.state_dict().items():
        assert torch.equal(other.state_dict()[k], v), k
    assert other_opt.state_dict()["state"][0]["step"] == 1


def test_resume_checks(tmp_path: Path) -> None:
    model, optimizer = _model()
    with pytest.raises(ConfigError, match="no checkpoint"):
        TrainingRun(tmp_path, TinyConfig(), model, optimizer, COLUMNS, _no_plot, rng_states).resume(torch.device("cpu"))
    TrainingRun(tmp_path, TinyConfig(network="other"), model, optimizer, COLUMNS, _no_plot, rng_states).save_checkpoint(1)
    with pytest.raises(ConfigError, match="checkpoint is of network 'other', not 'tiny'"):
        TrainingRun(tmp_path, TinyConfig(), model, optimizer, COLUMNS, _no_plot, rng_states).resume(torch.device("cpu"))


def test_resume_equals_uninterrupted_run(tmp_path: Path) -> None:
    full = _run_tiny(tmp_path / "full", TinyConfig())
    with pytest.raises(KeyboardInterrupt):
        _run_tiny(tmp_path / "part", TinyConfig(), stop_after=4)  # checkpoint of step 3 on disk
    assert torch.load(tmp_path / "part" / CHECKPOINT_NAME, weights_only=False)["step"] == 3
    assert [r["step"] for r in read_metrics(tmp_path / "part" / "metrics.csv")] == ["1", "2", "3"]
    part = _run_tiny(tmp_path / "part", TinyConfig(), resume=True)
    for k, v in full.model.state_dict().items():
        assert torch.equal(part.model.state_dict()[k], v), k
    a, b = read_metrics(tmp_path / "full" / "metrics.csv"), read_metrics(tmp_path / "part" / "metrics.csv")
    assert [r["step"] for r in b] == ["1", "2", "3", "4", "5", "6"] and a == b and b[-1]["val"] == "12"
    assert (tmp_path / "part" / "config.toml").read_text() == 'network = "tiny"\nsteps = 6\nckpt_every = 3\nlr = 0.1\n'


def test_finish_writes_when_nothing_was_trained(tmp_path: Path) -> None:
    _run_tiny(tmp_path, TinyConfig(steps=2, ckpt_every=0))
    (tmp_path / "metrics.csv").unlink()
    run = _run_tiny(tmp_path, TinyConfig(steps=2, ckpt_every=0), resume=True)  # already at ``steps``
    assert run.rows == [] and read_metrics(tmp_path / "metrics.csv") == []
    assert (tmp_path / "metrics.csv").read_bytes() == b"step,loss,val\r\n"


def test_rank_without_write_writes_nothing(tmp_path: Path) -> None:
    model, optimizer = _model()
    run = TrainingRun(tmp_path / "run", TinyConfig(), model, optimizer, COLUMNS, _no_plot, rng_states, write=False)
    run.begin()
    run.record({"step": 1})
    run.save(1)
    run.finish(1)
    assert not (tmp_path / "run").exists() and run.rows == []


def test_inference_checkpoint_is_deterministic_and_weights_only(tmp_path: Path) -> None:
    weights = {"w": torch.arange(4, dtype=torch.float32)}
    a = save_inference_checkpoint(tmp_path / "a.pt", weights, {"model": "tiny"}, 3)
    b = save_inference_checkpoint(tmp_path / "sub" / "b.pt", weights, {"model": "tiny"}, 3)
    assert a.read_bytes() == b.read_bytes()  # independent of the file (and temporary file) name
    state = torch.load(a, weights_only=True)
    assert state["step"] == 3 and state["config"] == {"model": "tiny"} and torch.equal(state["model"]["w"], weights["w"])


def test_read_training_checkpoint_checks(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="checkpoint not found"):
        read_training_checkpoint(tmp_path / "none.pt", "cemslam")
    save_torch(tmp_path / "bad.pt", {"weights": {}})
    with pytest.raises(ConfigError, match="not a cemslam training checkpoint"):
        read_training_checkpoint(tmp_path / "bad.pt", "cemslam")
    save_torch(tmp_path / "flow.pt", {"model": {}, "config": {"model": "cemnet"}, "step": 2})
    assert read_training_checkpoint(tmp_path / "flow.pt", "cemslam")["step"] == 2
    with pytest.raises(ConfigError, match="not a depth network training checkpoint"):
        read_training_checkpoint(tmp_path / "flow.pt", "depth network", ("depthnet",))


def test_plot_metric_curves_writes_png(tmp_path: Path) -> None:
    rows = [{"step": s, "loss": 1.0 / s, "zero": 0.0, "val": 0.1 * s} for s in range(1, 5)]
    plot_metric_curves(rows, tmp_path / "c.png", ("loss", "zero"), (("val", "v", "validation"), ("val", "v", "again")),
                       loss_yscale="log", skip_zero_losses=True)
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
