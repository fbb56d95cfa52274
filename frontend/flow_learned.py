"""Learned flow source: Net_OF (`cemslam.frontend.flow_net.FlowNet`) loaded from a training checkpoint."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from cemslam.frontend.checkpoints import load_inference_checkpoint
from cemslam.frontend.flow_net import FlowNet, FlowNetConfig

log = logging.getLogger(__name__)

BUNDLED_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "cemnet_flow.pt"
"""The checkpoint shipped inside the package (how it was trained: docs/training.md)."""


class _CheckpointNet:
    """A network loaded from an inference checkpoint that runs at the checkpoint's training resolution."""

    net: torch.nn.Module
    width: int
    height: int
    device: str
    path: Path

    def _load(self, net: torch.nn.Module, state: dict[str, Any], cfg: dict[str, Any], path: Path, device: str,
              what: str) -> None:
        net.load_state_dict(state["model"])
        self.net = net.eval().to(device)
        self.width, self.height = int(cfg["width"]), int(cfg["height"])
        self.device = device
        self.path = path
        log.info("loaded %s from %s (%dx%d, step %s)", what, path, self.width, self.height, state.get("step"))

    def _tensor(self, rgb: np.ndarray) -> torch.Tensor:
        """(H, W, 3) uint8 RGB -> (1, 3, height, width) float in [0, 1] at the network's resolution."""
        small = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return torch.from_numpy(small).permute(2, 0, 1)[None].float().div_(255.0).to(self.device)


HOMOGRAPHY_GRID_PX = 8
"""Spacing of the flow samples the coarse pass's homography is fitted to, pixels of the input."""
HOMOGRAPHY_RANSAC_PX = 2.0
"""RANSAC inlier distance of that fit, pixels of the input."""


class LearnedFlow(_CheckpointNet):
    """Dense flow from a trained Net_OF, coarse to fine.

    The network runs at its training resolution (stored in the checkpoint); inputs are resized to it and
    the flow is resized back and rescaled to pixels of the input. It predicts small displacements well and
    large ones short (fast rotation; measured in docs/training.md), so it runs twice:
    first at half its resolution, where the same motion is half as many pixels; a homography fitted to that coarse
    flow (the motion of a rotating camera, and of the dominant plane otherwise) warps the second image towards the
    first, the network at its own resolution measures what is left, and the flow is the homography composed with it.

    Args:
        checkpoint: a file written by ``cemslam train`` (``checkpoint_last.pt``) or exported from one;
            None means the bundled checkpoint.
        device: torch device.

    Raises:
        ConfigError: the checkpoint is missing or is not a CeMNet flow checkpoint.
    """

    def __init__(self, checkpoint: Path | str | None = None, device: str = "cpu") -> None:
        path = Path(checkpoint) if checkpoint else BUNDLED_CHECKPOINT
        state, cfg = load_inference_checkpoint(path, "cemnet", "CeMNet flow network", device)
        self._load(FlowNet(FlowNetConfig(**cfg["flownet"])), state, cfg, path, device, "Net_OF")

    @torch.no_grad()
    def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray) -> np.ndarray:
        """Flow from ``rgb0`` to ``rgb1``.

        Args:
            rgb0, rgb1: (H, W, 3) uint8 RGB images of one size.

        Returns:
            flow: (H, W, 2) float32 pixels of the input, ``(u, v)``.
        """
        if rgb0.ndim != 3 or rgb0.shape[2] != 3 or rgb0.shape != rgb1.shape or rgb0.dtype != np.uint8:
            raise ValueError(f"expected two (H, W, 3) uint8 images of one size, got {rgb0.shape}, {rgb1.shape}")
        h, w = rgb0.shape[:2]
        m = 2 ** self.net.config.levels
        coarse = (max(m, self.width // 2 // m * m), max(m, self.height // 2 // m * m))
        if coarse == (self.width, self.height):  # (too small to halve)
            return self._flow(rgb0, rgb1, (self.width, self.height))
        H = _homography(self._flow(rgb0, rgb1, coarse))
        if H is None:
            return self._flow(rgb0, rgb1, (self.width, self.height))
        warped = cv2.warpPerspective(rgb1, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_REPLICATE)
        return compose_homography(H, self._flow(rgb0, warped, (self.width, self.height)))

    @torch.no_grad()
    def _flow(self, rgb0: np.ndarray, rgb1: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """One pass of the network at ``size`` (width, height): (H, W, 2) float32 flow in pixels of the input."""
        h, w = rgb0.shape[:2]
        t0, t1 = (torch.from_numpy(cv2.resize(im, size, interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None].float()
                  .div_(255.0).to(self.device) for im in (rgb0, rgb1))
        flow = self.net(t0, t1)[0][0].permute(1, 2, 0).cpu().numpy()
        flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
        flow[..., 0] *= w / size[0]
        flow[..., 1] *= h / size[1]
        return flow.astype(np.float32)


def _homography(flow: np.ndarray) -> np.ndarray | None:
    """(3, 3) homography (pixel of the first image -> pixel of the second) fitted by RANSAC to ``flow`` (H, W, 2)
    pixels on a `HOMOGRAPHY_GRID_PX` grid; None when the fit fails."""
    h, w = flow.shape[:2]
    g = HOMOGRAPHY_GRID_PX
    vs, us = np.mgrid[g // 2: h: g, g // 2: w: g]
    src = np.stack([us.ravel(), vs.ravel()], axis=1).astype(np.float32)
    dst = src + flow[vs.ravel(), us.ravel()]
    if src.shape[0] < 8:
        return None
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, HOMOGRAPHY_RANSAC_PX)
    return None if H is None or not np.all(np.isfinite(H)) else H


def compose_homography(H: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """The flow (H, W, 2) float32 pixels of ``x -> H(x + residual(x))``: ``residual`` (H, W, 2) pixels is the flow
    from the first image to the second warped back by the (3, 3) homography ``H`` (first -> second image)."""
    h, w = residual.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    X = np.stack([xs + residual[..., 0], ys + residual[..., 1], np.ones_like(xs)], axis=-1) @ H.T
    return np.stack([X[..., 0] / X[..., 2] - xs, X[..., 1] / X[..., 2] - ys], axis=-1).astype(np.float32)


BUNDLED_CEMNET2 = Path(__file__).resolve().parent / "weights" / "cemnet2.pt"
"""The CeMNet^2 (Net_OF + Net_SEG) checkpoint shipped inside the package (how it was trained: docs/cemnet2.md)."""


class LearnedFlowSeg(_CheckpointNet):
    """Dense flow and a static/dynamic segmentation from a trained CeMNet^2 (`cemslam.frontend.segmentation`).

    Like `LearnedFlow`, the networks run at the training resolution stored in the checkpoint; the flow is
    resized back and rescaled to input pixels, the segmentation resized (nearest) to the input size. The
    assignment is the deterministic argmax of Net_SEG's logits (no Gumbel noise).

    Args:
        checkpoint: a ``cemslam train --network cemnet2`` checkpoint (or one exported from it); None means
            the bundled one.
        device: torch device.

    Raises:
        ConfigError: the checkpoint is missing or is not a CeMNet^2 checkpoint.
    """

    def __init__(self, checkpoint: Path | str | None = None, device: str = "cpu") -> None:
        from cemslam.frontend.segmentation import CeMNet2, SegNetConfig

        path = Path(checkpoint) if checkpoint else BUNDLED_CEMNET2
        state, cfg = load_inference_checkpoint(path, "cemnet2", "CeMNet^2", device)
        net = CeMNet2(FlowNetConfig(**cfg["flownet"]), SegNetConfig(**cfg["segnet"]))
        self._load(net, state, cfg, path, device, "CeMNet^2")

    @torch.no_grad()
    def predict(self, rgb0: np.ndarray, rgb1: np.ndarray, depth0_m: np.ndarray, intrinsics: np.ndarray
                ) -> dict[str, np.ndarray]:
        """Flow, dynamic mask and both layers' twists for a frame pair.

        Args:
            rgb0, rgb1: (H, W, 3) uint8 RGB images of one size.
            depth0_m: (H, W) depth of ``rgb0``, metres (0 = invalid).
            intrinsics: (4,) ``fx, fy, cx, cy`` of the input size, pixels.

        Returns:
            ``flow`` (H, W, 2) float32 input pixels; ``dynamic`` (H, W) bool (True: dynamic layer);
            ``twist_static``, ``twist_dynamic`` (6,) ``[tau, omega]`` at the network resolution
            (``exp(twist_static)`` is ``T_cur_ref``).
        """
        if rgb0.ndim != 3 or rgb0.shape[2] != 3 or rgb0.shape != rgb1.shape or rgb0.dtype != np.uint8:
            raise ValueError(f"expected two (H, W, 3) uint8 images of one size, got {rgb0.shape}, {rgb1.shape}")
        h, w = rgb0.shape[:2]
        if depth0_m.shape != (h, w):
            raise ValueError(f"depth0_m must be ({h}, {w}), got {depth0_m.shape}")
        K = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
        if K.shape != (4,):
            raise ValueError(f"intrinsics must be (4,) fx, fy, cx, cy, got {K.shape}")
        sx, sy = self.width / w, self.height / h
        d = cv2.resize(np.where(np.isfinite(depth0_m), depth0_m, 0).astype(np.float32), (self.width, self.height),
                       interpolation=cv2.INTER_NEAREST)
        inv = torch.from_numpy(np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0.0).astype(np.float32))[None, None]
        valid = (inv > 0).float()
        Ks = torch.tensor([[K[0] * sx, K[1] * sy, (K[2] + 0.5) * sx - 0.5, (K[3] + 0.5) * sy - 0.5]],
                          dtype=torch.float32)
        out = self.net(self._tensor(rgb0), self._tensor(rgb1), inv.to(self.device), inv.to(self.device),
                       valid.to(self.device), Ks.to(self.device), noise=False)
        flow = out["flow"][0].permute(1, 2, 0).cpu().numpy()
        flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
        flow[..., 0] *= w / self.width
        flow[..., 1] *= h / self.height
        dyn = (out["seg"][0, 1] > 0.5).cpu().numpy().astype(np.uint8)
        dyn = cv2.resize(dyn, (w, h), interpolation=cv2.INTER_NEAREST) > 0
        return {"flow": flow.astype(np.float32), "dynamic": dyn,
                "twist_static": out["twist_static"][0].double().cpu().numpy(),
                "twist_dynamic": out["twist_dynamic"][0].double().cpu().numpy()}

    def __call__(self, rgb0: np.ndarray, rgb1: np.ndarray, depth0_m: np.ndarray, intrinsics: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """``(flow (H, W, 2) float32 pixels, dynamic (H, W) bool)``; arguments as in `predict`."""
        p = self.predict(rgb0, rgb1, depth0_m, intrinsics)
        return p["flow"], p["dynamic"]
