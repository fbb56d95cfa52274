"""Training of the CeMNet flow network (Net_OF, self-/semi-supervised) and the Net_POSE baseline on TUM folders.

* `TrainConfig`: every setting, defaults in code, overridden by a TOML file and ``--set key=value`` (the
  machinery of `cemslam.config`; the keys are the `TrainConfig` fields, e.g. ``batch_size=4``,
  ``loss.mf=0.2``, ``flownet.levels=3``).
* `PairDataset` (`cemslam.train.data`): frame pairs ``(i, i + gap)`` of one or more sequences, resized to the
  training resolution.
* `train`: the loop (Adam, fixed seeds, checkpoints with exact resume, validation RPE, ``metrics.csv``,
  ``curves.png``, ``config.toml``: the files of `cemslam.train.loop.TrainingRun`), single process or
  DistributedDataParallel under ``torchrun``; `export_checkpoint` keeps its inference part.

Frame ranges (no train/val leakage): ``train_range`` and ``val_range`` are half-open ``[start, end)`` intervals
of associated frame indices of *each* sequence, given as fractions of the sequence length
(``range_unit = "fraction"``, the default: ``[0.0, 0.75]`` and ``[0.75, 1.0]``; the bound ``b`` becomes frame
``round(b * N)``) or as frame indices (``range_unit = "frame"``, e.g. ``[0, 450]`` and ``[450, 600]``). A pair
``(i, i + gap)`` belongs to a range only when both frames lie inside it, so no training pair touches a
validation frame as long as the two ranges do not overlap (checked).

Reproducibility: the model is initialised from ``seed``; the sample order of each epoch comes from a
`DistributedSampler` seeded with ``seed`` and the epoch; the augmentation of step ``s`` from a generator
seeded with ``(seed, s, rank)``. So a run resumed from ``checkpoint_last.pt`` continues exactly as the
uninterrupted run would (same batches, same augmentation, same Adam state).
"""

from __future__ import annotations

import logging
import os
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from cemslam.errors import ConfigError
from cemslam.frontend.checkpoints import checkpoint_network
from cemslam.frontend.flow_net import FlowNet, FlowNetConfig
from cemslam.frontend.motion_field import fit_twist
from cemslam.frontend.pose_net import PoseNet, PoseNetConfig
from cemslam.frontend.se3_torch import se3_exp, se3_inv, so3_angle
from cemslam.frontend.segmentation import CeMNet2, SegNetConfig
from cemslam.io.tum import DatasetConfig
from cemslam.train.cemnet2_losses import cemnet2_losses
from cemslam.train.data import FrameRange, PairDataset, RangeUnit, check_ranges, resolve_range
from cemslam.train.loop import (
    CHECKPOINT_NAME,
    Device,
    TrainingRun,
    is_due,
    metric_series,
    optimisation_step,
    plot_metric_curves,
    read_metrics,
    read_training_checkpoint,
    rng_states,
    save_inference_checkpoint,
    select_device,
    set_rng_states,
    write_metrics,
)
from cemslam.train.losses import LossWeights, cemnet_losses, loss_rot, loss_trans, pose_warp_loss
from cemslam.validation import Choice, Length, Range, validate

__all__ = [
    "CHECKPOINT_NAME", "METRIC_COLUMNS", "PairDataset", "TrainConfig", "build_model", "evaluate_rpe",
    "export_checkpoint", "init_flow_from_checkpoint", "load_train_config", "metric_series", "plot_curves",
    "read_metrics", "resolve_range", "train", "write_metrics",
]

log = logging.getLogger(__name__)

_Count = Annotated[int, Range(ge=0)]
"""A number of steps, pairs, workers or threads (0 allowed: its field says what 0 means)."""
_Weight = Annotated[float, Range(ge=0)]
"""A loss weight or jitter amplitude: a number >= 0 (0: off)."""

METRIC_COLUMNS = ("step", "epoch", "total", "of", "mf", "op", "warp", "trans", "rot", "smooth",
                  "area", "boot", "pose_seg", "dyn_fraction",
                  "val_trans_rmse_m", "val_rot_rmse_deg", "val_pairs")


@dataclass
class TrainConfig:
    """Everything a training run needs (keys of ``--set`` and of the TOML file)."""

    RENAMED_KEYS: ClassVar[dict[str, str]] = {"model": "network"}
    """Old key -> new key (`cemslam.renamed_keys`): "model" is the back end's TSDF model; this chooses a network."""

    network: Annotated[str, Choice("cemnet", "cemnet2", "posenet")] = "cemnet"
    """``cemnet`` (Net_OF flow network + ``MF†``, losses ``L_OF, L_MF, L_OP`` (+ supervised)) or ``posenet``
    (Net_POSE direct twist regression, loss ``L_3DWARP`` (+ supervised)) or ``cemnet2`` (CeMNet^2: Net_OF +
    Net_SEG static/dynamic layers, `cemslam.frontend.segmentation`; supervised losses on the static layer)."""
    width: Annotated[int, Range(ge=1)] = 160
    """Training image width, pixels (frames are resized, intrinsics scaled). For ``cemnet`` it must be
    divisible by ``2**flownet.levels``."""
    height: Annotated[int, Range(ge=1)] = 128
    """Training image height, pixels (same requirement as ``width``)."""
    gaps: Annotated[list[int], Length(1), Range(ge=1)] = field(default_factory=lambda: [1])
    """Frame gaps of the training pairs ``(i, i + gap)`` (validation always uses gap 1: RPE per frame)."""
    batch_size: Annotated[int, Range(ge=1)] = 8
    """Pairs per optimisation step *per process*."""
    lr: Annotated[float, Range(gt=0)] = 1e-3
    """Adam learning rate."""
    steps: _Count = 1000
    """Total optimisation steps (a resumed run continues up to this number)."""
    val_every: _Count = 100
    """Validate every this many steps (and at the last step); 0: only at the last step."""
    ckpt_every: _Count = 100
    """Write ``checkpoint_last.pt`` every this many steps (and at the last step)."""
    seed: int = 0
    """Seed of the initialisation, the sample order, the augmentation and the supervised subset."""
    supervised_fraction: Annotated[float, Range(ge=0, le=1)] = 0.0
    """Fraction in [0, 1] of the training reference frames (over all sequences with ground truth) whose
    ground-truth relative pose feeds ``L_trans`` / ``L_rot``; ``round(f * n)`` frames, chosen from ``seed``."""
    range_unit: RangeUnit = "fraction"
    """Unit of ``train_range`` / ``val_range``: ``fraction`` (of each sequence's length) or ``frame``."""
    train_range: FrameRange = field(default_factory=lambda: [0.0, 0.75])
    """Half-open ``[start, end)`` frames of each sequence used for training (see the module docstring)."""
    val_range: FrameRange = field(default_factory=lambda: [0.75, 1.0])
    """Half-open ``[start, end)`` frames of each sequence used for validation (disjoint from training)."""
    val_max_pairs: _Count = 0
    """Validate on at most this many (evenly spaced) validation pairs; 0: all."""
    augment: bool = True
    """Random brightness/contrast jitter, the same for both images of a pair."""
    brightness: _Weight = 0.1
    """Brightness jitter: an offset uniform in ``[-brightness, brightness]`` (image units, [0, 1])."""
    contrast: Annotated[float, Range(ge=0, lt=1)] = 0.1
    """Contrast jitter: a gain uniform in ``[1 - contrast, 1 + contrast]`` about the image mean."""
    loss: LossWeights = field(default_factory=LossWeights)
    """Loss weights (``of, mf, op`` for cemnet; ``trans, rot`` supervised; posenet's ``L_3DWARP`` has weight 1)."""
    flownet: FlowNetConfig = field(default_factory=FlowNetConfig)
    """Net_OF hyper-parameters (``network = "cemnet"``)."""
    posenet: PoseNetConfig = field(default_factory=PoseNetConfig)
    """Net_POSE hyper-parameters (``network = "posenet"``)."""
    segnet: SegNetConfig = field(default_factory=SegNetConfig)
    """Net_SEG hyper-parameters (``network = "cemnet2"``)."""
    seg_area: _Weight = 0.01
    """``cemnet2``: weight of the area prior on the dynamic layer (keeps it the smaller layer; 0: off)."""
    gumbel_tau: Annotated[float, Range(gt=0)] = 1.0
    """``cemnet2``: temperature of the straight-through Gumbel-softmax."""
    seg_bootstrap: _Weight = 1.0
    """``cemnet2``: initial weight of the segmentation bootstrap (pseudo-labels from the robust single-motion
    fit's outliers, `cemslam.train.cemnet2_losses`), decayed linearly to 0 over
    ``seg_bootstrap_steps``; 0: off."""
    seg_bootstrap_steps: _Count = 300
    """``cemnet2``: steps over which ``seg_bootstrap`` decays to 0."""
    seg_bootstrap_px: float = 1.0
    """``cemnet2``: pseudo-label threshold on the robust fit's flow residual, pixels (training resolution)."""
    seg_detach: bool = False
    """``cemnet2``: the warp losses do not back-propagate into Net_SEG through the hard assignment (Net_SEG
    then learns only from ``seg_area``, ``seg_bootstrap`` and ``seg_pose``); see `CeMNet2.forward`."""
    seg_pose: _Weight = 0.0
    """``cemnet2``: weight of the pose-label segmentation term on the supervised samples (pseudo-labels from
    the rigid warp by the ground-truth pose, `cemslam.train.cemnet2_losses.pose_consistency_labels`); 0: off."""
    static_data: list[str] = field(default_factory=list)
    """``cemnet2``: training folders (as given) in which nothing moves; on their supervised pairs ``seg_pose`` labels
    every pixel static (a label of the whole recording, not of its pixels)."""
    init_checkpoint: str = ""
    """Initialise Net_OF (``cemnet``, ``cemnet2``) from this checkpoint's flow network before training
    (``bundled``: the CeMNet checkpoint shipped with the package); ignored when resuming. For ``cemnet2``, a CeMNet^2
    checkpoint (``bundled_cemnet2``: the shipped one) initialises both Net_OF and Net_SEG: fine-tuning on new data."""
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    """How each sequence is read (depth scale, intrinsics override, start/max_frames/stride)."""
    gt_max_diff_s: float = 0.02
    """Largest frame/ground-truth timestamp difference, seconds."""
    frame_cache: Annotated[int, Range(ge=2)] = 64
    """Decoded (resized) frames kept in each dataset's LRU cache."""
    num_workers: _Count = 0
    """DataLoader worker processes."""
    device: Device = "auto"
    """``auto`` (CUDA when available, else CPU), ``cpu`` or ``cuda``."""
    torch_threads: _Count = 0
    """``torch.set_num_threads`` for the run; 0 leaves torch's default."""

    def __post_init__(self) -> None:
        validate(self)
        if self.network in ("cemnet", "cemnet2"):
            m = 2**self.flownet.levels
            if self.network == "cemnet2":
                m = max(m, 2 ** (self.segnet.levels + 1))
            if self.width % m or self.height % m:
                raise ValueError(
                    f"width and height must be divisible by {m} (flownet/segnet levels), got {self.width}x{self.height}"
                )
        elif min(self.width, self.height) < 2**self.posenet.levels:
            raise ValueError(f"width and height must be >= 2**posenet.levels = {2**self.posenet.levels}")
        check_ranges(self.range_unit, self.train_range, self.val_range)


def load_train_config(
    path: Path | str | None = None, overrides: list[str] | None = None, base: TrainConfig | None = None
) -> TrainConfig:
    """Defaults (or ``base``), then the TOML file at ``path``, then each ``key=value`` override (later wins).

    Raises:
        ConfigError: unreadable file, unknown key, wrong type or invalid value.
    """
    from cemslam.config import load_dataclass

    return load_dataclass(TrainConfig, path, overrides, base)

# ------------------------------------------------------------------------------------ model, losses, evaluation


def _dist_info() -> tuple[int, int]:
    """``(rank, world_size)`` from the torchrun environment (``(0, 1)`` otherwise)."""
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def build_model(config: TrainConfig) -> nn.Module:
    """The network of ``config.network`` (initialised from the current torch RNG state)."""
    if config.network == "cemnet2":
        return CeMNet2(config.flownet, config.segnet)
    return FlowNet(config.flownet) if config.network == "cemnet" else PoseNet(config.posenet)


def init_flow_from_checkpoint(model: nn.Module, path: str) -> None:
    """Load the Net_OF weights of checkpoint ``path`` (``bundled``: the shipped one) into ``model``; a CeMNet^2
    checkpoint (``bundled_cemnet2``: the shipped one) into a CeMNet^2 ``model`` loads Net_SEG too.

    Raises:
        ConfigError: missing file, not a flow checkpoint, or a Net_OF of another shape.
    """
    from cemslam.frontend.flow_learned import BUNDLED_CEMNET2, BUNDLED_CHECKPOINT

    p = {"bundled": BUNDLED_CHECKPOINT, "bundled_cemnet2": BUNDLED_CEMNET2}.get(path, Path(path))
    if not p.is_file():
        raise ConfigError(f"{p}: init_checkpoint not found")
    state = torch.load(p, map_location="cpu", weights_only=False)
    kind = checkpoint_network(state.get("config")) if isinstance(state, dict) else None
    if kind not in ("cemnet", "cemnet2"):
        raise ConfigError(f"{p}: not a CeMNet checkpoint (network {kind!r})")
    weights = state["model"]
    whole = kind == "cemnet2" and isinstance(model, CeMNet2)
    if kind == "cemnet2" and not whole:
        weights = {k[len("flownet."):]: v for k, v in weights.items() if k.startswith("flownet.")}
    target = model.flownet if isinstance(model, CeMNet2) and not whole else model
    try:
        target.load_state_dict(weights)
    except RuntimeError as e:
        what = "Net_OF / Net_SEG shapes differ from the flownet / segnet config" if whole else \
            "Net_OF shapes differ from flownet config"
        raise ConfigError(f"{p}: {what} ({str(e).splitlines()[0]})") from None
    log.info("initialised %s from %s (step %s)", "Net_OF and Net_SEG" if whole else "Net_OF", p, state.get("step"))


def _augment(batch: dict[str, Any], config: TrainConfig, gen: torch.Generator) -> None:
    """In-place brightness/contrast jitter of ``rgb0``/``rgb1`` (the same per pair), clamped to [0, 1]."""
    b = batch["rgb0"].shape[0]
    gain = 1.0 + (torch.rand(b, 1, 1, 1, generator=gen) * 2 - 1) * config.contrast
    offset = (torch.rand(b, 1, 1, 1, generator=gen) * 2 - 1) * config.brightness
    for k in ("rgb0", "rgb1"):
        x = batch[k]
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        batch[k] = ((x - mean) * gain.to(x) + mean + offset.to(x)).clamp(0.0, 1.0)


def _forward_twist(model: nn.Module, config: TrainConfig, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
    """``(twist (B, 6), flow0 (B, 2, H, W) or None)`` predicted for a batch (twist: ``exp ≈ T_cur_ref``)."""
    if config.network == "cemnet":
        flows = model(batch["rgb0"], batch["rgb1"], batch["inv_depth0"], batch["inv_depth1"])
        flow = flows[0]
        return fit_twist(batch["inv_depth0"], flow, batch["depth_valid0"], batch["intrinsics"]), flow
    if config.network == "cemnet2":
        out = model(batch["rgb0"], batch["rgb1"], batch["inv_depth0"], batch["inv_depth1"], batch["depth_valid0"],
                    batch["intrinsics"], tau=config.gumbel_tau)
        return out["twist_static"], out["flow"]
    return model(batch["rgb0"], batch["rgb1"], batch["inv_depth0"], batch["inv_depth1"]), None


def _losses(model: nn.Module, config: TrainConfig, batch: dict[str, Tensor], step: int = 0) -> dict[str, Tensor]:
    """Loss terms (scalars) and ``"total"`` for a batch (``step``: the optimisation step, for schedules)."""
    sup = batch["supervised"].bool()
    T_gt = batch["T_cur_ref"]
    if config.network == "cemnet":
        flows = model(batch["rgb0"], batch["rgb1"], batch["inv_depth0"], batch["inv_depth1"])
        out = cemnet_losses(batch["rgb0"], batch["rgb1"], flows[0], batch["inv_depth0"], batch["depth_valid0"],
                            batch["intrinsics"], config.loss, T_gt=T_gt if bool(sup.any()) else None,
                            supervised_mask=sup)
        out.pop("twist", None)
        return out
    if config.network == "cemnet2":
        res = model(batch["rgb0"], batch["rgb1"], batch["inv_depth0"], batch["inv_depth1"], batch["depth_valid0"],
                    batch["intrinsics"], tau=config.gumbel_tau, detach_seg=config.seg_detach)
        boot = config.seg_bootstrap * max(0.0, 1.0 - step / max(config.seg_bootstrap_steps, 1))
        return cemnet2_losses(batch["rgb0"], batch["rgb1"], res, batch["depth_valid0"], config.loss,
                              seg_area=config.seg_area, tau=config.gumbel_tau,
                              T_gt=T_gt if bool(sup.any()) else None, supervised_mask=sup,
                              bootstrap=boot, bootstrap_px=config.seg_bootstrap_px, pose_seg=config.seg_pose,
                              inv_depth0=batch["inv_depth0"], inv_depth1=batch["inv_depth1"],
                              intrinsics=batch["intrinsics"], static_scene=batch.get("static_scene"))
    twist = model(batch["rgb0"], batch["rgb1"], batch["inv_depth0"], batch["inv_depth1"])
    T_pred = se3_exp(twist)
    zero = twist.new_zeros(())
    out = {"warp": pose_warp_loss(batch["rgb0"], batch["rgb1"], batch["depth0"], T_pred, batch["intrinsics"]),
           "trans": zero, "rot": zero}
    if bool(sup.any()):
        out["trans"] = loss_trans(T_pred[sup], T_gt[sup])
        out["rot"] = loss_rot(T_pred[sup], T_gt[sup])
    total = out["warp"]
    for name in ("trans", "rot"):
        lam = getattr(config.loss, name)
        if lam > 0:
            total = total + lam * out[name]
    out["total"] = total
    return out


def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}


@torch.no_grad()
def evaluate_rpe(model: nn.Module, config: TrainConfig, dataset: PairDataset, device: torch.device) -> dict[str, float]:
    """Per-frame RPE of the predicted camera motion on the pairs of ``dataset`` that have ground truth.

    Camera motion ``T_ref_cur = exp(twist)^-1`` is compared with the ground truth ``T_cur_ref^-1``:
    ``E = T_ref_cur_gt^-1 T_ref_cur_pred``, translation error ``||t(E)||`` (m), rotation ``angle(E)`` (deg).

    Returns:
        ``{"trans_rmse_m", "rot_rmse_deg", "trans_mean_m", "rot_mean_deg", "n_pairs"}`` (NaN without pairs).
    """
    was_training = model.training
    model.eval()
    idx = [k for k in range(len(dataset)) if dataset._pair_gt(*dataset.pairs[k]) is not None]
    if config.val_max_pairs and len(idx) > config.val_max_pairs:
        idx = [idx[int(t)] for t in np.linspace(0, len(idx) - 1, config.val_max_pairs).round()]
    errs_t: list[Tensor] = []
    errs_r: list[Tensor] = []
    for k in range(0, len(idx), config.batch_size):
        items = [dataset[t] for t in idx[k : k + config.batch_size]]
        batch = _to(torch.utils.data.default_collate(items), device)
        twist, _ = _forward_twist(model, config, batch)
        T_ref_cur = se3_inv(se3_exp(twist.double()))
        T_ref_cur_gt = se3_inv(batch["T_cur_ref"].double())
        E = se3_inv(T_ref_cur_gt) @ T_ref_cur
        errs_t.append(torch.linalg.vector_norm(E[:, :3, 3], dim=-1).cpu())
        errs_r.append(torch.rad2deg(so3_angle(E[:, :3, :3], eps=0.0)).cpu())
    model.train(was_training)
    if not errs_t:
        nan = float("nan")
        return {"trans_rmse_m": nan, "rot_rmse_deg": nan, "trans_mean_m": nan, "rot_mean_deg": nan, "n_pairs": 0}
    et, er = torch.cat(errs_t), torch.cat(errs_r)
    return {"trans_rmse_m": float(et.square().mean().sqrt()), "rot_rmse_deg": float(er.square().mean().sqrt()),
            "trans_mean_m": float(et.mean()), "rot_mean_deg": float(er.mean()), "n_pairs": int(et.numel())}


def plot_curves(rows: list[dict[str, Any]], path: Path) -> None:
    """Training loss and validation RPE against the step, written to ``path`` (PNG, matplotlib Agg)."""
    plot_metric_curves(rows, path, ("total", "of", "mf", "op", "warp", "trans", "rot"),
                       (("val_trans_rmse_m", "RPE trans RMSE (m)", "validation (per frame)"),
                        ("val_rot_rmse_deg", "RPE rot RMSE (deg)", "validation (per frame)")),
                       skip_zero_losses=True)


# ----------------------------------------------------------------------------------------------- train

def train(
    data_dirs: list[Path | str], out_dir: Path | str, config: TrainConfig | None = None, resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``config.network`` on the training pairs of ``data_dirs``; write checkpoints, metrics and plots.

    Outputs in ``out_dir`` (rank 0 only): ``checkpoint_last.pt`` (model, optimizer, step, config, rng
    states), ``metrics.csv`` (one row per step: losses; validation rows add the RPE), ``curves.png``,
    ``config.toml``.

    Under ``torchrun`` (``WORLD_SIZE > 1``) the model is wrapped in DistributedDataParallel over gloo, each
    process draws ``batch_size`` pairs per step from a `DistributedSampler`, and only rank 0 validates and
    writes files.

    Args:
        data_dirs: TUM folders (each split by ``train_range`` / ``val_range``).
        out_dir: output folder (created).
        config: settings; defaults to `TrainConfig()`.
        resume: continue from ``out_dir/checkpoint_last.pt`` (step, weights, optimizer, rng states).
        progress: show a tqdm bar (rank 0).

    Returns:
        ``{"step", "losses" (last step's terms), "val" (last validation, `evaluate_rpe`), "out_dir",
        "checkpoint", "n_train_pairs", "n_val_pairs", "n_supervised_frames"}``.

    Raises:
        DatasetError: bad folders or empty ranges. ConfigError: resuming without a checkpoint, or with a
        checkpoint of another model.
    """
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel
    from torch.utils.data.distributed import DistributedSampler
    from tqdm import tqdm

    config = config if config is not None else TrainConfig()
    out = Path(out_dir)
    rank, world = _dist_info()
    distributed = world > 1
    if distributed and not dist.is_initialized():
        dist.init_process_group("gloo")
    is_main = rank == 0
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    device = select_device(config.device)
    if distributed and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())

    if is_main:
        out.mkdir(parents=True, exist_ok=True)
    train_set = PairDataset(data_dirs, config.width, config.height, config.train_range, config.range_unit,
                            config.gaps, config.dataset, config.supervised_fraction, config.seed,
                            config.gt_max_diff_s, config.frame_cache, config.static_data)
    val_set = PairDataset(data_dirs, config.width, config.height, config.val_range, config.range_unit, [1],
                          config.dataset, 0.0, config.seed, config.gt_max_diff_s, config.frame_cache)
    log.info("%d training pairs, %d validation pairs, %d supervised frames", len(train_set), len(val_set),
             len(train_set.supervised_frames))

    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    model = build_model(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    run = TrainingRun(out, config, model, optimizer, METRIC_COLUMNS, plot_curves, rng_states, write=is_main)
    step = 0
    if resume:
        step, rng = run.resume(device)
        set_rng_states(rng)
    elif config.init_checkpoint and config.network in ("cemnet", "cemnet2"):
        init_flow_from_checkpoint(model, config.init_checkpoint)
    # Net_OF's confidence head takes no part in the losses: DDP must tolerate unused parameters.
    net: nn.Module = model
    if distributed:
        net = DistributedDataParallel(model, find_unused_parameters=config.network in ("cemnet", "cemnet2"))
    run.begin(step if resume else None)

    sampler = DistributedSampler(train_set, num_replicas=world, rank=rank, shuffle=True, seed=config.seed)
    per_rank = len(sampler)
    bs = min(config.batch_size, per_rank)
    batches_per_epoch = per_rank // bs

    losses: dict[str, float] = {}
    val: dict[str, float] = {}
    bar = tqdm(total=config.steps, initial=step, desc=f"train {config.network}", unit="step",
               disable=not (progress and is_main))
    net.train()
    while step < config.steps:
        epoch, skip = divmod(step, batches_per_epoch)
        sampler.set_epoch(epoch)
        order = list(sampler)
        batches = [order[k * bs : (k + 1) * bs] for k in range(batches_per_epoch)][skip:]
        loader = DataLoader(train_set, batch_sampler=batches, num_workers=config.num_workers)
        for batch in loader:
            if step >= config.steps:
                break
            batch = _to(batch, device)
            if config.augment:
                gen = torch.Generator().manual_seed(config.seed * 1_000_003 + step * 101 + rank)
                _augment(batch, config, gen)
            terms = _losses(net, config, batch, step)
            losses = optimisation_step(optimizer, terms)
            step += 1
            row: dict[str, Any] = {"step": step, "epoch": epoch, **losses}
            last = step == config.steps
            if is_main and is_due(step, config.val_every, last):
                val = evaluate_rpe(model, config, val_set, device)
                row.update(val_trans_rmse_m=val["trans_rmse_m"], val_rot_rmse_deg=val["rot_rmse_deg"],
                           val_pairs=val["n_pairs"])
                log.info("step %d: val RPE %.4f m %.3f deg over %d pairs", step, val["trans_rmse_m"],
                         val["rot_rmse_deg"], val["n_pairs"])
            run.record(row)
            if is_due(step, config.ckpt_every, last):
                run.save(step)
                if distributed:
                    dist.barrier()
            bar.update(1)
            bar.set_postfix(loss=f"{losses['total']:.4f}")
    bar.close()
    run.finish(step)
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return {"step": step, "losses": losses, "val": val, "out_dir": str(out), "checkpoint": str(run.checkpoint_path),
            "n_train_pairs": len(train_set), "n_val_pairs": len(val_set),
            "n_supervised_frames": len(train_set.supervised_frames)}


def export_checkpoint(src: Path | str, dst: Path | str) -> Path:
    """Write the inference part of a training checkpoint (model weights, config, step) to ``dst``.

    The result is what `cemslam.frontend.flow_learned.LearnedFlow` loads (``torch.load(weights_only=True)``),
    without the optimizer and RNG states.

    Raises:
        ConfigError: ``src`` is missing or not a training checkpoint.
    """
    state = read_training_checkpoint(src, "cemslam")
    weights = {k: v.float() for k, v in state["model"].items()}
    return save_inference_checkpoint(dst, weights, state["config"], int(state.get("step", -1)))
