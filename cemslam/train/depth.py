"""Training of the monocular depth network (`cemslam.frontend.depth_net.DepthNet`) on TUM folders.

Supervised by the folders' sensor depth, masked where it is invalid, with the scale-invariant plus berHu loss
of `cemslam.train.depth_losses`. The RGB-only mode (``cemslam run --rgb-only``) uses the result.

* `DepthTrainConfig`: every setting, defaults in code, overridden by a TOML file and ``--set key=value``
  (`cemslam.train.flow.load_train_config` with this dataclass as base; keys such as ``batch_size=4``,
  ``loss.metric=0.5``, ``net.base_channels=16``).
* `DepthFrameDataset`: the frames of one or more sequences inside a frame range, decoded once and kept in
  memory at the training resolution (uint8 RGB + float32 depth: 160x128 is 100 kB a frame).
* `train_depth`: the loop (Adam with a cosine learning-rate decay, fixed seeds, ``checkpoint_last.pt`` with
  exact resume, validation depth error, ``metrics.csv``, ``curves.png``, ``config.toml``) and
  `export_depth_checkpoint` (weights only, float16, what `cemslam.frontend.depth_predictor` loads).

Frame ranges work as in `cemslam.train.flow` (``range_unit``, ``train_range``, ``val_range``: half-open, per
sequence, disjoint). Batches and augmentation of step ``s`` come from a generator seeded with ``(seed, s)``,
so a resumed run continues exactly as the uninterrupted one.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar

import cv2
import numpy as np
import torch
from torch import Tensor

from cemslam.errors import DatasetError
from cemslam.frontend.checkpoints import checkpoint_network
from cemslam.frontend.depth_net import DepthNet, DepthNetConfig
from cemslam.io.tum import DatasetConfig, TumSequence
from cemslam.train.data import FrameRange, RangeUnit, check_ranges, resolve_range
from cemslam.train.depth_losses import DepthLossWeights, depth_losses, depth_metrics, valid_mask
from cemslam.train.loop import (
    CHECKPOINT_NAME,
    Device,
    TrainingRun,
    is_due,
    optimisation_step,
    plot_metric_curves,
    read_training_checkpoint,
    save_inference_checkpoint,
    select_device,
)
from cemslam.validation import Choice, Range, validate

__all__ = [
    "CHECKPOINT_NAME", "METRIC_COLUMNS", "MODEL_NAME", "DepthFrameDataset", "DepthTrainConfig",
    "augment", "evaluate_depth", "export_depth_checkpoint", "learning_rate",
    "load_depth_train_config", "plot_depth_curves", "resize_for_net", "train_depth",
]

log = logging.getLogger(__name__)

MODEL_NAME = "depthnet"
METRIC_COLUMNS = ("step", "lr", "total", "si", "metric", "val_abs_rel", "val_rmse_m", "val_delta1")


@dataclass
class DepthTrainConfig:
    """Everything a depth training run needs (keys of ``--set`` and of the TOML file)."""

    RENAMED_KEYS: ClassVar[dict[str, str]] = {"model": "network"}
    """Old key -> new key (`cemslam.renamed_keys`): "model" is the back end's TSDF model; this names a network."""

    network: Annotated[str, Choice(MODEL_NAME)] = MODEL_NAME
    """Always ``depthnet`` (recorded in checkpoints)."""
    width: int = 160
    """Training (and inference) width, pixels; divisible by ``2**net.levels``."""
    height: int = 128
    """Training (and inference) height, pixels; divisible by ``2**net.levels``."""
    batch_size: Annotated[int, Range(ge=1)] = 8
    """Images per optimisation step."""
    lr: Annotated[float, Range(gt=0)] = 1e-3
    """Initial Adam learning rate."""
    lr_final_fraction: Annotated[float, Range(gt=0, le=1)] = 0.05
    """The learning rate decays along a cosine to this fraction of ``lr`` at ``steps``."""
    weight_decay: Annotated[float, Range(ge=0)] = 1e-5
    """Adam L2 weight decay."""
    steps: Annotated[int, Range(ge=0)] = 2000
    """Total optimisation steps (a resumed run continues up to this number)."""
    val_every: Annotated[int, Range(ge=0)] = 250
    """Validate every this many steps (and at the last step); 0: only at the last step."""
    ckpt_every: Annotated[int, Range(ge=0)] = 250
    """Write ``checkpoint_last.pt`` every this many steps (and at the last step)."""
    seed: int = 0
    """Seed of the initialisation, the batches and the augmentation."""
    range_unit: RangeUnit = "fraction"
    """Unit of ``train_range`` / ``val_range``: ``fraction`` (of each sequence's length) or ``frame``."""
    train_range: FrameRange = field(default_factory=lambda: [0.0, 0.75])
    """Half-open ``[start, end)`` frames of each sequence used for training."""
    val_range: FrameRange = field(default_factory=lambda: [0.75, 1.0])
    """Half-open ``[start, end)`` frames of each sequence used for validation (disjoint from training)."""
    augment: bool = True
    """Random horizontal flips and brightness/contrast jitter."""
    brightness: Annotated[float, Range(ge=0)] = 0.1
    """Brightness jitter: an offset uniform in ``[-brightness, brightness]`` (image units, [0, 1])."""
    contrast: Annotated[float, Range(ge=0, lt=1)] = 0.15
    """Contrast jitter: a gain uniform in ``[1 - contrast, 1 + contrast]`` about the image mean."""
    loss: DepthLossWeights = field(default_factory=DepthLossWeights)
    """Loss weights."""
    net: DepthNetConfig = field(default_factory=DepthNetConfig)
    """Network hyper-parameters."""
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    """How each sequence is read (depth scale, intrinsics override, start/max_frames/stride)."""
    device: Device = "auto"
    """``auto`` (CUDA when available, else CPU), ``cpu`` or ``cuda``."""
    torch_threads: Annotated[int, Range(ge=0)] = 0
    """``torch.set_num_threads`` for the run; 0 leaves torch's default."""

    def __post_init__(self) -> None:
        validate(self)
        m = 2**self.net.levels
        if self.width < m or self.height < m or self.width % m or self.height % m:
            raise ValueError(f"width and height must be positive multiples of 2**net.levels = {m}, "
                             f"got {self.width}x{self.height}")
        check_ranges(self.range_unit, self.train_range, self.val_range)


def load_depth_train_config(path: Path | str | None = None, overrides: list[str] | None = None) -> DepthTrainConfig:
    """Defaults, then the TOML file at ``path``, then each ``key=value`` override.

    Raises:
        ConfigError: unreadable file, unknown key, wrong type or invalid value.
    """
    from cemslam.config import load_dataclass

    return load_dataclass(DepthTrainConfig, path, overrides)


def resize_for_net(rgb: np.ndarray, depth_m: np.ndarray | None, width: int, height: int) -> tuple[
        np.ndarray, np.ndarray | None]:
    """Resize ``rgb`` (H, W, 3) uint8 (area) and ``depth_m`` (H, W) metres (nearest, keeps 0 = invalid)."""
    if rgb.shape[:2] != (height, width):
        interp = cv2.INTER_AREA if rgb.shape[1] > width else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (width, height), interpolation=interp)
        if depth_m is not None:
            depth_m = cv2.resize(depth_m, (width, height), interpolation=cv2.INTER_NEAREST)
    return rgb, depth_m


class DepthFrameDataset:
    """The frames of ``data_dirs`` inside ``frame_range``, in memory at ``width`` x ``height``.

    Attributes:
        rgb: (N, H, W, 3) uint8; depth: (N, H, W) float32 metres (0 = invalid); index: (N, 2) int
        ``(sequence, frame)``.

    Raises:
        DatasetError: unreadable folders, or no frame in the range.
    """

    def __init__(self, data_dirs: list[Path | str], width: int, height: int, frame_range: list[float],
                 unit: str = "fraction", dataset_config: DatasetConfig | None = None) -> None:
        if not data_dirs:
            raise DatasetError("no training data folders given")
        rgbs, depths, index = [], [], []
        for s, d in enumerate(data_dirs):
            seq = TumSequence(d, dataset_config)
            start, end = resolve_range(frame_range, unit, len(seq))
            for i in range(start, end):
                f = seq.frame(i)
                if f.depth_m is None:
                    raise DatasetError(f"{d}: depth training needs depth images")
                rgb, depth = resize_for_net(f.rgb, f.depth_m, width, height)
                rgbs.append(rgb)
                depths.append(np.where(np.isfinite(depth), depth, 0.0).astype(np.float32))
                index.append((s, i))
        if not rgbs:
            raise DatasetError(f"no frames in range {frame_range} ({unit}) of {data_dirs}")
        self.rgb = np.stack(rgbs)
        self.depth = np.stack(depths)
        self.index = np.asarray(index, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.rgb)

    def batch(self, idx: np.ndarray | list[int]) -> tuple[Tensor, Tensor]:
        """``(rgb (B, 3, H, W) float32 in [0, 1], depth (B, 1, H, W) float32 metres)`` of frames ``idx``."""
        idx = np.asarray(idx, dtype=np.int64)
        rgb = torch.from_numpy(self.rgb[idx]).permute(0, 3, 1, 2).float().div_(255.0)
        depth = torch.from_numpy(self.depth[idx])[:, None]
        return rgb, depth


def augment(rgb: Tensor, depth: Tensor, config: DepthTrainConfig, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Random horizontal flip (image and depth together) and brightness/contrast jitter of ``rgb``.

    Args:
        rgb: (B, 3, H, W) in [0, 1]; depth: (B, 1, H, W) metres.
    """
    b = rgb.shape[0]
    flip = torch.rand(b, generator=gen) < 0.5
    rgb, depth = rgb.clone(), depth.clone()
    rgb[flip] = rgb[flip].flip(-1)
    depth[flip] = depth[flip].flip(-1)
    gain = 1.0 + (torch.rand(b, 1, 1, 1, generator=gen) * 2 - 1) * config.contrast
    offset = (torch.rand(b, 1, 1, 1, generator=gen) * 2 - 1) * config.brightness
    mean = rgb.mean(dim=(1, 2, 3), keepdim=True)
    return ((rgb - mean) * gain + mean + offset).clamp(0.0, 1.0), depth


def learning_rate(config: DepthTrainConfig, step: int) -> float:
    """Cosine decay from ``lr`` at step 0 to ``lr * lr_final_fraction`` at ``steps``."""
    t = min(max(step / max(config.steps, 1), 0.0), 1.0)
    f = config.lr_final_fraction + (1 - config.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * t))
    return config.lr * f


@torch.no_grad()
def evaluate_depth(model: DepthNet, dataset: DepthFrameDataset, device: torch.device,
                   batch_size: int = 16) -> dict[str, float]:
    """Depth error (`depth_metrics`, pooled over all valid pixels) of ``model`` on every frame of ``dataset``."""
    was_training = model.training
    model.eval()
    preds = []
    for k in range(0, len(dataset), batch_size):
        rgb, _ = dataset.batch(np.arange(k, min(k + batch_size, len(dataset))))
        preds.append(model.depth(rgb.to(device)).cpu().numpy()[:, 0])
    model.train(was_training)
    return depth_metrics(np.concatenate(preds), dataset.depth)


def plot_depth_curves(rows: list[dict[str, Any]], path: Path) -> None:
    """Training losses and validation AbsRel / delta<1.25 against the step (PNG, matplotlib Agg)."""
    plot_metric_curves(rows, path, ("total", "si", "metric"),
                       (("val_abs_rel", "AbsRel", "validation"), ("val_delta1", "delta < 1.25", "validation")),
                       loss_style={"lw": 0.6}, loss_yscale="log")


def train_depth(
    data_dirs: list[Path | str], out_dir: Path | str, config: DepthTrainConfig | None = None, resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Train `DepthNet` on the training frames of ``data_dirs``; write checkpoints, metrics and plots.

    Outputs in ``out_dir``: ``checkpoint_last.pt`` (model, optimizer, step, config, rng state),
    ``depth_net.pt`` (the exported inference checkpoint, `export_depth_checkpoint`), ``metrics.csv``,
    ``curves.png``, ``config.toml``.

    Returns:
        ``{"step", "losses" (last step), "val" (last validation, `depth_metrics`), "out_dir", "checkpoint",
        "exported", "n_train_frames", "n_val_frames"}``.

    Raises:
        DatasetError: bad folders or empty ranges. ConfigError: resuming without a (depth) checkpoint.
    """
    from tqdm import tqdm

    config = config if config is not None else DepthTrainConfig()
    out = Path(out_dir)
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    cv2.setNumThreads(1)
    device = select_device(config.device)
    out.mkdir(parents=True, exist_ok=True)
    train_set = DepthFrameDataset(data_dirs, config.width, config.height, config.train_range, config.range_unit,
                                  config.dataset)
    try:
        val_set: DepthFrameDataset | None = DepthFrameDataset(data_dirs, config.width, config.height,
                                                              config.val_range, config.range_unit, config.dataset)
    except DatasetError:
        val_set = None
        log.warning("no validation frames in range %s", config.val_range)
    log.info("%d training frames, %d validation frames", len(train_set), len(val_set) if val_set else 0)

    torch.manual_seed(config.seed)
    model = DepthNet(config.net).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    run = TrainingRun(out, config, model, optimizer, METRIC_COLUMNS, plot_depth_curves, torch.get_rng_state)
    step = 0
    if resume:
        step, rng = run.resume(device)
        torch.set_rng_state(rng)
    run.begin(step if resume else None)

    losses: dict[str, float] = {}
    val: dict[str, float] = {}
    bar = tqdm(total=config.steps, initial=step, desc="train depthnet", unit="step", disable=not progress)
    model.train()
    n = len(train_set)
    bs = min(config.batch_size, n)
    while step < config.steps:
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + step * 101 + 7)
        idx = torch.randperm(n, generator=gen)[:bs].numpy()
        rgb, depth = train_set.batch(idx)
        if config.augment:
            rgb, depth = augment(rgb, depth, config, gen)
        rgb, depth = rgb.to(device), depth.to(device)
        lr = learning_rate(config, step)
        for g in optimizer.param_groups:
            g["lr"] = lr
        log_pred = model(rgb)
        valid = valid_mask(depth, config.net.depth_min_m, config.net.depth_max_m)
        terms = depth_losses(log_pred, depth, valid, config.loss)
        losses = optimisation_step(optimizer, terms)
        step += 1
        row: dict[str, Any] = {"step": step, "lr": lr, **losses}
        last = step == config.steps
        if val_set is not None and is_due(step, config.val_every, last):
            val = evaluate_depth(model, val_set, device)
            row.update(val_abs_rel=val["abs_rel"], val_rmse_m=val["rmse_m"], val_delta1=val["delta1"])
            log.info("step %d: val AbsRel %.4f RMSE %.4f m delta1 %.3f", step, val["abs_rel"], val["rmse_m"],
                     val["delta1"])
        run.record(row)
        if is_due(step, config.ckpt_every, last):
            run.save(step)
        bar.update(1)
        bar.set_postfix(loss=f"{losses['total']:.4f}")
    bar.close()
    run.finish(step)  # writes only when nothing was trained in this call (already at ``steps``)
    exported = export_depth_checkpoint(run.checkpoint_path, out / "depth_net.pt")
    return {"step": step, "losses": losses, "val": val, "out_dir": str(out), "checkpoint": str(run.checkpoint_path),
            "exported": str(exported), "n_train_frames": len(train_set),
            "n_val_frames": len(val_set) if val_set is not None else 0}


def export_depth_checkpoint(src: Path | str, dst: Path | str, half: bool = True) -> Path:
    """Write the inference part of a depth training checkpoint (weights, config, step) to ``dst``.

    Floating-point weights are stored as float16 with ``half`` (half the size; the predictor computes in
    float32). The result loads with ``torch.load(weights_only=True)``.

    Raises:
        ConfigError: ``src`` is missing or not a depth training checkpoint.
    """
    state = read_training_checkpoint(src, "depth network", (MODEL_NAME,))
    weights = {k: (v.half() if half and v.is_floating_point() else v) for k, v in state["model"].items()}
    cfg = {"network": checkpoint_network(state["config"]), **{k: state["config"][k] for k in ("width", "height", "net")}}
    return save_inference_checkpoint(dst, weights, cfg, int(state.get("step", -1)))
