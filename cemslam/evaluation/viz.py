"""What the network sees for one frame pair, as data: flow, the motion fields of the fitted twists, layers, warp
errors (`PairView`), and the computations on arrays that make it: the ``MF†`` fits and ``MF(rho, T)`` of
`cemslam.frontend.segmentation.LayerFitter` / `two_layer_fit` / `robust_single_fit` (`layer_fits`), the bilinear
warp `cemslam.frontend.warp.backward_warp` (`photometric_error`). Running the front end on two frames of a sequence
is `cemslam.diagnostics.pair.compute_pair`'s; the panels are drawn by `cemslam.evaluation.viz_panels`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["FIELDS", "WARPS", "PairView", "layer_fits", "photometric_error", "region_means"]

log = logging.getLogger(__name__)

FIELDS = ("global", "static", "dynamic")
"""The motion fields, in panel order."""
WARPS = ("flow", *FIELDS)
"""The warps whose photometric error is shown: the optical flow, then each motion field."""


@dataclass
class PairView:
    """Everything the panels of one frame pair show, at working resolution (h, w)."""

    frames: tuple[int, int]
    """``(I, J)``, positions in the (strided) sequence."""
    frontend: str
    """``frontend.method``."""
    layers: str
    """Where the static/dynamic split comes from, in words (for the caption)."""
    rgb_i: np.ndarray
    """(h, w, 3) uint8 RGB of frame I."""
    rgb_j: np.ndarray
    """(h, w, 3) uint8 RGB of frame J."""
    valid: np.ndarray
    """(h, w) bool: frame I has a usable depth there (the pixels every fit uses)."""
    flow: np.ndarray
    """(h, w, 2) float32 optical flow from I to J, pixels."""
    fields: dict[str, np.ndarray]
    """`FIELDS` -> (h, w, 2) float32 motion field ``MF(rho, T)`` of that fit, pixels."""
    twists: dict[str, np.ndarray]
    """`FIELDS` -> (6,) twist ``[tau (m), omega (rad)]``, ``exp(twist) = T_J_I`` (scene motion in camera I)."""
    static: np.ndarray
    """(h, w) bool static layer of frame I."""
    dynamic: np.ndarray
    """(h, w) bool dynamic layer of frame I (the complement of ``static``)."""
    difference: np.ndarray
    """(h, w) float32 ``|I_J(x) - I_I(x)|`` without a warp, [0, 1]."""
    errors: dict[str, np.ndarray]
    """`WARPS` -> (h, w) float32 photometric error of that warp, [0, 1]; NaN where not evaluated (the sample point
    leaves the image, or, for the motion fields, frame I has no depth)."""
    mean_errors: dict[str, dict[str, float]]
    """Region (``all``, ``static``, ``dynamic``) -> `WARPS` -> mean photometric error over the pixels of that
    region where every warp is evaluated (NaN for an empty region)."""
    max_flow_px: float
    """Largest optical-flow magnitude, pixels: the saturation of the flow colour code."""
    frontend_twist: np.ndarray | None = None
    """(6,) the front end's own estimate of the pair (`FrontEnd.track_with_flow` with this flow and, for ``cemnet2``,
    the dynamic layer left out: IRLS plus refinement), as a twist like ``twists``; None when it failed."""
    frontend_reason: str = ""
    """Why the front end's estimate failed (empty when it did not)."""
    left_out: np.ndarray | None = None
    """(h, w) bool pixels of frame I the front end's estimate left out as moving (``cemnet2``: Net_SEG's split after
    the evidence gate, `cemslam.frontend.dynamic_gate`); None: nothing segmented (all False in the panel)."""
    frontend_background_fit: bool = False
    """The front end's estimate is its refit on the deeper samples (`TrackingQuality.background_fit`): after the
    left-out pixels, what was left still held more than one motion."""
    carried: np.ndarray | None = None
    """(h, w) bool mask of frame I carried from the pair before (frames I-1 -> I through the front end, as a run
    carries it): the second proposal of the evidence gate; None: nothing carried (no learned split, or I = 0)."""
    frontend_shift_sigma: float = float("nan")
    """How far leaving the gated mask out moved the front end's estimate, its standard deviations
    (`TrackingQuality.mover_shift_sigma`); NaN: not tested (nothing gated)."""
    frontend_mask_dropped: bool = False
    """The gate kept a mask, but it did not move the estimate enough to stand, or the camera motion explained its
    pixels as well as their own motion (`TrackingQuality.mover_mask_dropped`)."""
    frontend_motion_gain: float = float("nan")
    """The gated mask's photometric misfit under the camera motion over that under its own rigid motion
    (`TrackingQuality.mover_motion_gain`); NaN: not tested."""

    def summary(self) -> dict[str, Any]:
        """The numbers of this pair (JSON-ready; a NaN mean is null)."""
        def number(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        dynamic_fraction = float(self.dynamic[self.valid].mean()) if self.valid.any() else 0.0
        def fraction(mask: np.ndarray | None) -> float:  # of the pixels with depth
            return 0.0 if mask is None or not self.valid.any() else float(mask[self.valid].mean())

        left_out = fraction(self.left_out)
        return {
            "frames": list(self.frames), "frontend": self.frontend, "layers": self.layers,
            "size": [int(self.flow.shape[1]), int(self.flow.shape[0])], "max_flow_px": float(self.max_flow_px),
            "valid_depth_fraction": float(self.valid.mean()), "dynamic_fraction": dynamic_fraction,
            "left_out_fraction": left_out,
            "twists": {k: [float(x) for x in v] for k, v in self.twists.items()},
            "frontend_twist": None if self.frontend_twist is None else [float(x) for x in self.frontend_twist],
            "frontend_failure": self.frontend_reason,
            "frontend_background_fit": self.frontend_background_fit,
            "carried_fraction": fraction(self.carried),
            "frontend_shift_sigma": number(self.frontend_shift_sigma),
            "frontend_mask_dropped": self.frontend_mask_dropped,
            "frontend_motion_gain": number(self.frontend_motion_gain),
            "mean_photometric_error": {r: {k: number(v) for k, v in d.items()} for r, d in self.mean_errors.items()},
        }


def photometric_error(rgb_i: np.ndarray, rgb_j: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``|I_J(x + flow(x)) - I_I(x)|`` with the front end's bilinear warp (`backward_warp`).

    Args:
        rgb_i, rgb_j: (h, w, 3) uint8 RGB of frames I and J.
        flow: (h, w, 2) pixels, I to J.

    Returns:
        (h, w) float32: the absolute difference of RGB in [0, 1], averaged over the three channels; NaN where the
        sample point leaves image J.
    """
    import torch

    from cemslam.frontend.warp import backward_warp

    h, w = rgb_i.shape[:2]
    if rgb_i.shape != (h, w, 3) or rgb_j.shape != (h, w, 3) or flow.shape != (h, w, 2):
        raise ValueError(f"need (h, w, 3) images and an (h, w, 2) flow, got {rgb_i.shape}, {rgb_j.shape}, {flow.shape}")
    img_j = torch.from_numpy(np.ascontiguousarray(rgb_j)).permute(2, 0, 1)[None].float() / 255.0
    u = torch.from_numpy(np.ascontiguousarray(flow, dtype=np.float32)).permute(2, 0, 1)[None]
    with torch.no_grad():
        warped, in_view = backward_warp(img_j, u)
    err = np.abs(warped[0].permute(1, 2, 0).numpy() - rgb_i.astype(np.float32) / 255.0).mean(axis=2)
    return np.where(in_view[0, 0].numpy() > 0, err, np.nan).astype(np.float32)


def layer_fits(flow: np.ndarray, depth_m: np.ndarray, valid: np.ndarray, intrinsics: np.ndarray,
          dynamic: np.ndarray | None, inlier_px: float) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """The global, static and dynamic fits of ``flow`` (h, w, 2) px with depth ``depth_m`` (h, w) m, ``valid`` (h, w)
    bool and ``intrinsics`` (4,) px; the layers are ``dynamic`` (h, w) bool or, when None, the outliers of the robust
    single fit (residual >= ``inlier_px``).

    Returns:
        ``(fields: name -> (h, w, 2) px, twists: name -> (6,), dynamic (h, w) bool)``.
    """
    import torch

    from cemslam.frontend.segmentation import LayerFitter, robust_single_fit, two_layer_fit

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))

    inv = t(np.where(valid, 1.0 / np.maximum(depth_m, 1e-6), 0.0))[None, None]
    v = t(valid)[None, None]
    K = t(intrinsics)[None]
    U = t(flow).permute(2, 0, 1)[None]
    with torch.no_grad():
        fitter = LayerFitter(inv, K, v)
        twist_g = fitter.fit(U, v)
        if dynamic is None:
            _, residual = robust_single_fit(inv, U, v, K, fitter=fitter)
            dynamic = (residual[0].norm(dim=0).numpy() >= inlier_px) & valid
        d = t(dynamic)[None, None]
        twist_s, twist_d, _ = two_layer_fit(inv, U, torch.cat([1.0 - d, d], dim=1), v, K, fitter=fitter)
    twists = {"global": twist_g, "static": twist_s, "dynamic": twist_d}
    fields = {k: fitter.field(tw)[0].permute(1, 2, 0).numpy().astype(np.float32) for k, tw in twists.items()}
    return fields, {k: tw[0].numpy().copy() for k, tw in twists.items()}, dynamic


def region_means(errors: dict[str, np.ndarray], valid: np.ndarray, static: np.ndarray) -> dict[str, dict[str, float]]:
    """Mean of each error map over the pixels (of ``valid``, split by ``static``) where every map is evaluated."""
    common = valid & np.all([np.isfinite(e) for e in errors.values()], axis=0)
    regions = {"all": common, "static": common & static, "dynamic": common & ~static}
    return {r: {k: float(e[m].mean()) if m.any() else float("nan") for k, e in errors.items()} for r, m in regions.items()}
