"""The parts every training loop shares: checkpoints with exact resume, ``metrics.csv``, curves, export.

`TrainingRun` owns the files of one run in its output folder:

* ``checkpoint_last.pt``: ``{"model", "optimizer", "step", "config" (the config dataclass as a dict),
  "rng"}`` where ``rng`` is whatever the loop needs to continue exactly (`rng_states` for the flow loop, the
  torch generator state for the depth loop);
* ``metrics.csv``: one row per step, the loop's columns, missing values empty;
* ``curves.png``: the loop's plot of the rows;
* ``config.toml``: the run's settings (`cemslam.config.config_to_toml`).

Checkpoints and metrics are replaced atomically (`cemslam.io.atomic`), so an interrupted run always leaves a
complete checkpoint and the metrics of the steps up to it. `read_training_checkpoint` and
`save_inference_checkpoint` are the two halves of exporting the inference part of a checkpoint.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import math
import random
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
from torch import nn

from cemslam.errors import ConfigError
from cemslam.evaluation.plots import pyplot
from cemslam.frontend.checkpoints import checkpoint_network
from cemslam.io.atomic import write_atomic
from cemslam.validation import Choice

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint_last.pt"
"""File name of the training checkpoint in a run's output folder."""

Rows = list[dict[str, Any]]


DEVICES = ("auto", "cpu", "cuda")
"""Values of a training config's ``device`` (`select_device`)."""

Device = Annotated[str, Choice(*DEVICES)]
"""A ``device`` config field."""


def select_device(name: str) -> torch.device:
    """``auto`` (CUDA when available, else CPU), ``cpu`` or ``cuda`` as a torch device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def is_due(step: int, every: int, last: bool) -> bool:
    """Whether something done "every ``every`` steps and at the last step" (0: only at the last) is due."""
    return last or bool(every and step % every == 0)


def optimisation_step(optimizer: torch.optim.Optimizer, terms: dict[str, torch.Tensor]) -> dict[str, float]:
    """Back-propagate ``terms["total"]`` and step ``optimizer``; return every term (scalar tensors) as a float."""
    optimizer.zero_grad(set_to_none=True)
    terms["total"].backward()
    optimizer.step()
    return {k: float(v.detach()) for k, v in terms.items()}


# ----------------------------------------------------------------------------------------------- rng


def rng_states() -> dict[str, Any]:
    """The states of the torch, numpy, Python and (when present) CUDA generators."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_states(states: dict[str, Any]) -> None:
    """Restore generator states saved by `rng_states` (CUDA only when it was saved and is available)."""
    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])
    if states.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


# ----------------------------------------------------------------------------------------------- files


def save_torch(path: Path | str, obj: Any) -> Path:
    """``torch.save(obj)`` to ``path`` atomically.

    The object is written through a file object, so the archive's inner folder name is torch's fixed
    ``archive`` and the bytes do not depend on the temporary file's name.
    """

    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            torch.save(obj, f)

    return write_atomic(path, write)


def read_metrics(path: Path) -> list[dict[str, str]]:
    """Rows of a run's ``metrics.csv`` (empty when there is none yet)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def write_metrics(path: Path, rows: Rows, columns: Sequence[str]) -> None:
    """Write ``rows`` as ``metrics.csv`` with ``columns`` (missing values empty), atomically."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in columns})
    text = buf.getvalue()
    write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8", newline=""))


def metric_series(rows: Rows, name: str) -> tuple[list[float], list[float]]:
    """``(steps, values)`` of one metrics column, skipping empty and non-finite entries."""
    xs, ys = [], []
    for r in rows:
        v = r.get(name, "")
        if v not in ("", None) and math.isfinite(float(v)):
            xs.append(float(r["step"]))
            ys.append(float(v))
    return xs, ys


def plot_metric_curves(
    rows: Rows,
    path: Path,
    losses: Sequence[str],
    validation: Sequence[tuple[str, str, str]],
    loss_style: dict[str, Any] | None = None,
    loss_yscale: str = "linear",
    skip_zero_losses: bool = False,
) -> None:
    """Training losses (left) and two validation metrics against the step, written to ``path`` (PNG).

    Args:
        rows: metrics rows (``step`` and the named columns).
        path: the PNG to write.
        losses: columns drawn in the loss panel.
        validation: ``(column, y label, title)`` of each of the two validation panels.
        loss_style: extra matplotlib line arguments of the loss curves (``{"lw": 0.6}``).
        loss_yscale: y scale of the loss panel (``linear`` or ``log``).
        skip_zero_losses: leave out loss columns that are empty or zero at every step.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, 1 + len(validation), figsize=(13, 3.6))
    for name in losses:
        xs, ys = metric_series(rows, name)
        if not skip_zero_losses or (xs and any(y != 0 for y in ys)):
            axes[0].plot(xs, ys, label=name, **(loss_style or {}))
    axes[0].set(xlabel="step", ylabel="loss", title="training losses", yscale=loss_yscale)
    axes[0].legend(fontsize=7)
    for ax, (name, label, title) in zip(axes[1:], validation, strict=True):
        ax.plot(*metric_series(rows, name), "o-")
        ax.set(xlabel="step", ylabel=label, title=title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def read_training_checkpoint(src: Path | str, what: str, model_names: Sequence[str] | None = None) -> dict[str, Any]:
    """A training checkpoint (``model`` and ``config`` at least), loaded on the CPU.

    Args:
        src: the checkpoint file.
        what: its kind for the error message (``"cemslam"``: "not a cemslam training checkpoint").
        model_names: the networks accepted (`checkpoint_network` of its config); ``None``: any.

    Raises:
        ConfigError: ``src`` is missing, not a training checkpoint, or of another model.
    """
    src = Path(src)
    if not src.is_file():
        raise ConfigError(f"{src}: checkpoint not found")
    state = torch.load(src, map_location="cpu", weights_only=False)
    if (not isinstance(state, dict) or "model" not in state or not isinstance(state.get("config"), dict)
            or (model_names is not None and checkpoint_network(state["config"]) not in model_names)):
        raise ConfigError(f"{src}: not a {what} training checkpoint")
    return state


def save_inference_checkpoint(dst: Path | str, weights: dict[str, torch.Tensor], config: dict[str, Any],
                              step: int) -> Path:
    """Write ``{"model": weights, "config": config, "step": step}`` to ``dst`` atomically (folder created).

    The result loads with ``torch.load(weights_only=True)``.
    """
    return save_torch(dst, {"model": weights, "config": config, "step": int(step)})


# ----------------------------------------------------------------------------------------------- run


class TrainingRun:
    """The output folder of one training run: checkpoint, resume, ``metrics.csv``, ``curves.png``, ``config.toml``.

    Typical use (``step`` counts completed optimisation steps)::

        run = TrainingRun(out, config, model, optimizer, COLUMNS, plot, rng_states)
        step = 0
        if resume:
            step, rng = run.resume(device)
            set_rng_states(rng)
        run.begin(step if resume else None)
        while step < config.steps:
            ...; step += 1
            run.record(row)
            if is_due(step, config.ckpt_every, step == config.steps):
                run.save(step)
        run.finish(step)

    Args:
        out: output folder (created by `begin` when ``write``).
        config: the run's settings, a dataclass with a ``model`` field (recorded in the checkpoint).
        model: the network whose ``state_dict`` is saved (unwrapped, not the DistributedDataParallel).
        optimizer: its optimizer.
        columns: the ``metrics.csv`` columns.
        plot: draws ``curves.png`` from the rows (``plot(rows, path)``).
        rng_state: returns the generator state saved with each checkpoint.
        write: whether this process writes files (False on all but rank 0 of a distributed run).
    """

    def __init__(self, out: Path | str, config: Any, model: nn.Module, optimizer: torch.optim.Optimizer,
                 columns: Sequence[str], plot: Callable[[Rows, Path], None], rng_state: Callable[[], Any],
                 write: bool = True) -> None:
        self.out = Path(out)
        self.config = config
        self.model = model
        self.optimizer = optimizer
        self.columns = tuple(columns)
        self.plot = plot
        self.rng_state = rng_state
        self.write = write
        self.rows: Rows = []
        self._written_at = -1

    @property
    def checkpoint_path(self) -> Path:
        """``out / checkpoint_last.pt``."""
        return self.out / CHECKPOINT_NAME

    @property
    def metrics_path(self) -> Path:
        """``out / metrics.csv``."""
        return self.out / "metrics.csv"

    def resume(self, device: torch.device) -> tuple[int, Any]:
        """Load weights and optimizer state from the checkpoint; return ``(step, saved rng state)``.

        Raises:
            ConfigError: there is no checkpoint, or it is of another network than ``config.network``.
        """
        path = self.checkpoint_path
        if not path.is_file():
            raise ConfigError(f"{path}: no checkpoint to resume from")
        ckpt = torch.load(path, map_location=device, weights_only=False)
        found = checkpoint_network(ckpt.get("config")) if isinstance(ckpt, dict) else None
        if found != self.config.network:
            raise ConfigError(f"{path}: checkpoint is of network {found!r}, not {self.config.network!r}")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        log.info("resumed from %s at step %d", path, step)
        return step, ckpt["rng"]

    def begin(self, resumed_step: int | None = None) -> None:
        """Write ``config.toml``; when resuming at ``resumed_step``, keep the metrics rows up to it."""
        if not self.write:
            return
        from cemslam.config import config_to_toml

        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.toml").write_text(config_to_toml(self.config))
        if resumed_step is not None:
            self.rows = [r for r in read_metrics(self.metrics_path) if int(r["step"]) <= resumed_step]

    def record(self, row: dict[str, Any]) -> None:
        """Append one step's metrics row (written by the next `save` or `finish`)."""
        if self.write:
            self.rows.append(row)

    def save_checkpoint(self, step: int) -> None:
        """Write ``checkpoint_last.pt`` at ``step`` (weights, optimizer, step, config, rng state)."""
        if not self.write:
            return
        state = {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "step": step,
                 "config": dataclasses.asdict(self.config), "rng": self.rng_state()}
        save_torch(self.checkpoint_path, state)

    def write_metrics(self) -> None:
        """Write ``metrics.csv`` and ``curves.png`` from the rows so far."""
        if self.write:
            write_metrics(self.metrics_path, self.rows, self.columns)
            self.plot(self.rows, self.out / "curves.png")

    def save(self, step: int) -> None:
        """Checkpoint, metrics and curves at ``step``."""
        self.save_checkpoint(step)
        self.write_metrics()
        self._written_at = step

    def finish(self, step: int) -> None:
        """At the end of the loop: write what `save` has not written at ``step`` (nothing trained in this call)."""
        if self._written_at == step:
            return
        if self.write and not self.checkpoint_path.is_file():
            self.save_checkpoint(step)
        self.write_metrics()
