"""The depth a run uses: the sensor's, or predicted from RGB (``dataset.rgb_only``); its static part."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cemslam.config import Config
from cemslam.errors import CemslamError
from cemslam.io.tum import Frame

DepthFn = Callable[[np.ndarray], np.ndarray]
"""Predicts depth from colour: (H, W, 3) uint8 RGB -> (H, W) float32 metres."""


def frame_depth(frame: Frame, depth_fn: DepthFn | None) -> np.ndarray:
    """The frame's sensor depth, or ``depth_fn(rgb)`` (metres, (H, W)) for a frame read without depth."""
    if frame.depth_m is not None:
        return frame.depth_m
    if depth_fn is None:
        raise CemslamError(f"frame {frame.index}: no depth (dataset.rgb_only) and no depth predictor")
    return depth_fn(frame.rgb)


def static_depth(depth_m: np.ndarray, dynamic_mask: np.ndarray | None) -> np.ndarray:
    """``depth_m`` (h, w) metres with the pixels of ``dynamic_mask`` (h, w) bool (if any) set to 0 (invalid)."""
    return depth_m if dynamic_mask is None else np.where(dynamic_mask, np.float32(0.0), depth_m).astype(np.float32)


class TimedDepthPredictor:
    """`DepthPredictor` of ``mono_depth.checkpoint`` that also accumulates its wall-clock time."""

    def __init__(self, config: Config) -> None:
        from cemslam.frontend.depth_predictor import DepthPredictor

        self.predictor = DepthPredictor(config.mono_depth.checkpoint or None)
        self.n = 0
        self.total_s = 0.0

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W) float32 metres predicted for (H, W, 3) uint8 RGB."""
        t0 = time.perf_counter()
        depth = self.predictor(rgb)
        self.total_s += time.perf_counter() - t0
        self.n += 1
        return depth

    def report(self) -> dict[str, Any]:
        """The ``depth`` section of a run report."""
        p = self.predictor
        return {"source": "predicted", "network": "DepthNet (cemslam train-depth)", "checkpoint": str(p.path),
                "checkpoint_step": p.step, "network_resolution": [p.width, p.height], "n_predicted": self.n,
                "mean_predict_ms": 1000 * self.total_s / max(self.n, 1)}
