"""Training data of the flow / pose networks: frame ranges and `PairDataset` (frame pairs at the training size).

Frame ranges (no train/val leakage): ``train_range`` and ``val_range`` are half-open ``[start, end)`` intervals
of associated frame indices of *each* sequence, given as fractions of the sequence length
(``range_unit = "fraction"``: the bound ``b`` becomes frame ``round(b * N)``) or as frame indices
(``range_unit = "frame"``). A pair ``(i, i + gap)`` belongs to a range only when both frames lie inside it.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from cemslam.errors import DatasetError
from cemslam.geometry.lie import se3_inv
from cemslam.geometry.trajectory import read_tum
from cemslam.io.association import associate
from cemslam.io.tum import DatasetConfig, TumSequence
from cemslam.validation import Choice, Length, Range

RANGE_UNITS = ("fraction", "frame")
"""Units of ``train_range`` / ``val_range`` (``range_unit``)."""

RangeUnit = Annotated[str, Choice(*RANGE_UNITS)]
"""A ``range_unit`` config field."""

FrameRange = Annotated[list[float], Length(2, 2), Range(ge=0)]
"""A ``train_range`` / ``val_range`` config field: ``[start, end)``, both >= 0 (see `check_ranges`)."""


def check_ranges(range_unit: str, train_range: list[float], val_range: list[float]) -> None:
    """The rules between a training config's frame-range fields (their types and bounds are declared).

    Raises:
        ValueError: a range is empty (``start >= end``), a fraction beyond 1, or the two ranges overlap.
    """
    for name, r in (("train_range", train_range), ("val_range", val_range)):
        if not r[0] < r[1] or (range_unit == "fraction" and r[1] > 1.0):
            raise ValueError(f"{name} must be [start, end) with 0 <= start < end (<= 1 for fractions), got {r}")
    (a0, a1), (b0, b1) = train_range, val_range
    if a0 < b1 and b0 < a1:
        raise ValueError(f"train_range {train_range} and val_range {val_range} overlap")


def resolve_range(rng: list[float], unit: str, n_frames: int) -> tuple[int, int]:
    """Frame interval ``[start, end)`` (clipped to ``[0, n_frames]``) of a ``train_range``/``val_range``."""
    if unit == "fraction":
        start, end = round(rng[0] * n_frames), round(rng[1] * n_frames)
    else:
        start, end = int(rng[0]), int(rng[1])
    return max(0, min(start, n_frames)), max(0, min(end, n_frames))


def _resize_frame(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[
        np.ndarray, np.ndarray, np.ndarray]:
    """Resize rgb (area), depth (nearest) to ``width`` x ``height``; scale ``K = [fx, fy, cx, cy]`` (pixels)."""
    h0, w0 = depth.shape
    sx, sy = width / w0, height / h0
    if (w0, h0) != (width, height):
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    K = np.array([K[0] * sx, K[1] * sy, (K[2] + 0.5) * sx - 0.5, (K[3] + 0.5) * sy - 0.5], dtype=np.float64)
    return rgb, depth, K


class PairDataset(Dataset):
    """Frame pairs ``(i, i + gap)`` of one or more TUM folders, resized to the training resolution.

    Each item is a dict of tensors:

    * ``rgb0``, ``rgb1``: (3, H, W) float32 in [0, 1];
    * ``inv_depth0``, ``inv_depth1``: (1, H, W) float32, 1/metres, 0 where the depth is invalid;
    * ``depth0``: (1, H, W) float32 metres (0 = invalid); ``depth_valid0``: (1, H, W) float32 0/1;
    * ``intrinsics``: (4,) float32 ``fx, fy, cx, cy`` of the resized image, pixels;
    * ``T_cur_ref``: (4, 4) float32 ground truth ``T_1_0 = T_world_cam1^-1 T_world_cam0`` (identity when unknown);
    * ``has_gt``: bool; ``supervised``: bool (ground truth used by the supervised losses);
    * ``static_scene``: bool, the pair's folder is one of ``static_dirs`` (nothing in it moves);
    * ``seq``, ``i``, ``j``: int, the sequence and frame indices of the pair.

    Frames are decoded lazily; the most recent ``cache_size`` decoded frames of each sequence are kept (LRU).

    Args:
        data_dirs: TUM folders.
        width, height: output resolution, pixels.
        frame_range: ``[start, end)`` per `resolve_range` (``unit``) applied to each sequence.
        unit: ``fraction`` or ``frame``.
        gaps: frame gaps.
        dataset_config: how each folder is read.
        supervised_fraction: fraction of reference frames (with ground truth) marked ``supervised``.
        seed: seed of the supervised subset.
        gt_max_diff_s: frame/ground-truth association tolerance, seconds.
        cache_size: decoded frames kept per sequence.
        static_dirs: the folders of ``data_dirs`` in which nothing moves (compared as resolved paths).

    Raises:
        DatasetError: unreadable folders, or no pair at all in the range.
    """

    def __init__(
        self,
        data_dirs: list[Path | str],
        width: int,
        height: int,
        frame_range: list[float],
        unit: str = "fraction",
        gaps: list[int] | tuple[int, ...] = (1,),
        dataset_config: DatasetConfig | None = None,
        supervised_fraction: float = 0.0,
        seed: int = 0,
        gt_max_diff_s: float = 0.02,
        cache_size: int = 64,
        static_dirs: list[Path | str] | None = None,
    ) -> None:
        if not data_dirs:
            raise DatasetError("no training data folders given")
        self.width, self.height = int(width), int(height)
        self.cache_size = int(cache_size)
        self.sequences: list[TumSequence] = []
        static = {Path(d).resolve() for d in static_dirs or []}
        self.static_scene: list[bool] = [Path(d).resolve() in static for d in data_dirs]
        self._gt: list[np.ndarray | None] = []  # per sequence: (N, 4, 4) T_world_cam, NaN where unknown
        pairs: list[tuple[int, int, int]] = []
        self.ranges: list[tuple[int, int]] = []
        for s, d in enumerate(data_dirs):
            seq = TumSequence(d, dataset_config)
            self.sequences.append(seq)
            self._gt.append(self._load_gt(seq, gt_max_diff_s))
            start, end = resolve_range(frame_range, unit, len(seq))
            self.ranges.append((start, end))
            for gap in gaps:
                pairs.extend((s, i, i + gap) for i in range(start, end - gap))
        if not pairs:
            raise DatasetError(f"no frame pairs in range {frame_range} ({unit}) with gaps {list(gaps)} of {data_dirs}")
        self.pairs = pairs
        self._caches: list[OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]] = [
            OrderedDict() for _ in self.sequences
        ]
        # Supervised subset: reference frames (with ground truth for the pair) chosen from the seed.
        candidates = sorted({(s, i) for s, i, j in pairs if self._pair_gt(s, i, j) is not None})
        k = round(supervised_fraction * len(candidates))
        order = np.random.default_rng(seed).permutation(len(candidates))[:k]
        self.supervised_frames: set[tuple[int, int]] = {candidates[int(t)] for t in order}

    @staticmethod
    def _load_gt(seq: TumSequence, max_diff_s: float) -> np.ndarray | None:
        if seq.groundtruth_path is None:
            return None
        traj = read_tum(seq.groundtruth_path)
        ia, ib = associate(seq.timestamps_s, traj.timestamps_s, max_diff_s)
        out = np.full((len(seq), 4, 4), np.nan)
        out[ia] = traj.T_world_cam[ib]
        return out

    def _pair_gt(self, s: int, i: int, j: int) -> np.ndarray | None:
        gt = self._gt[s]
        if gt is None or np.isnan(gt[i, 0, 0]) or np.isnan(gt[j, 0, 0]):
            return None
        return se3_inv(gt[j]) @ gt[i]  # T_cur_ref = T_world_cur^-1 T_world_ref

    def __len__(self) -> int:
        return len(self.pairs)

    def _frame(self, s: int, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cache = self._caches[s]
        if i in cache:
            cache.move_to_end(i)
            return cache[i]
        f = self.sequences[s].frame(i)
        item = _resize_frame(f.rgb, f.depth_m, f.intrinsics.as_array(), self.width, self.height)
        cache[i] = item
        while len(cache) > self.cache_size:
            cache.popitem(last=False)
        return item

    def __getitem__(self, idx: int) -> dict[str, Any]:
        s, i, j = self.pairs[idx]
        rgb0, d0, K = self._frame(s, i)
        rgb1, d1, _ = self._frame(s, j)

        def img(a: np.ndarray) -> Tensor:
            return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1))).float() / 255.0

        def inv(d: np.ndarray) -> Tensor:
            d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
            return torch.from_numpy(np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0.0).astype(np.float32))[None]

        T = self._pair_gt(s, i, j)
        depth0 = torch.from_numpy(np.where(np.isfinite(d0) & (d0 > 0), d0, 0.0).astype(np.float32))[None]
        return {
            "rgb0": img(rgb0),
            "rgb1": img(rgb1),
            "inv_depth0": inv(d0),
            "inv_depth1": inv(d1),
            "depth0": depth0,
            "depth_valid0": (depth0 > 0).float(),
            "intrinsics": torch.from_numpy(K.astype(np.float32)),
            "T_cur_ref": torch.from_numpy((T if T is not None else np.eye(4)).astype(np.float32)),
            "has_gt": T is not None,
            "supervised": T is not None and (s, i) in self.supervised_frames,
            "static_scene": self.static_scene[s],
            "seq": s,
            "i": i,
            "j": j,
        }
