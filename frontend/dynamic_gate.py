"""Moving-object masks with geometric evidence: the learned split is kept only where the geometry agrees.

CeMNet^2's Net_SEG proposes a dynamic layer, but on real data it also takes static structure (textureless walls,
motion blur, fast rotation): pixels it calls dynamic are then lost to the estimate for nothing, and on a static
scene with little texture left the fit degrades. `gate_dynamic_mask` keeps a proposed pixel only when the geometry
of its neighbourhood says it moves on its own. The camera motion is first fitted to the samples no proposal takes
(the static fit); then the proposal is cut into square cells (``cell_px``, at working resolution) and each cell's
share of it is tested on the flow residuals ``r`` of its samples under the static fit:

1. **A motion of its own explains it better.** A static patch's residuals are flow noise, scattered around zero;
   a patch that moves on its own has residuals that share a direction. The cell moves when its mean residual
   magnitude ``mean |r|`` exceeds both ``min_residual_px`` and ``min_residual_ratio`` times the scatter around the
   cell's own mean motion, ``mean |r - mean(r)|`` (a patch's own motion is a translation to first order). The test
   is a ratio, so it holds whatever the flow noise is (blur, fast rotation), and an object moving by a fraction of
   a pixel still stands out when its motion is coherent.
2. **Depth disagreement.** The cell also moves when at least ``min_depth_fraction`` of its samples land where the
   current frame's depth disagrees with the static fit's prediction (``|Z_cur - Z_pred| > depth_abs_m + depth_rel *
   Z``): a person walking towards the camera.
3. **Area prior.** Cells with fewer than ``min_cell_samples`` proposed samples go back to the static layer, and the
   whole mask is dropped when what is kept covers less than ``min_area`` of the samples (nothing moves) or more
   than ``max_area`` (too little is left to carry the camera motion).

The temporal signal (the previous pair's gated mask carried along the flow to the reference frame,
`DynamicGateConfig.carry`) is a second proposal, tested on its own: a region the network misses for a frame is
still tested, and one that has stopped moving is given back.

What the gate keeps must also matter to the estimate (``min_shift_sigma``, applied by the front end with
`cemslam.frontend.moving_objects.mask_matters`): static structure that the cell test takes (rolling shutter, blur and
depth misregistration leave coherent residuals too) barely moves the estimate when it is left in; a mover pulls it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

from cemslam.validation import Range, validate

__all__ = ["DynamicGateConfig", "GateResult", "depth_disagrees", "gate_dynamic_mask"]


@dataclass
class DynamicGateConfig:
    """Settings of the evidence gate on the ``cemnet2`` dynamic layer (``[frontend.dynamic]``)."""

    evidence: bool = True
    """Keep only the proposed cells the geometry says move (False: the proposals as they are, area prior only)."""
    carry: bool = True
    """Add the previous pair's mask, carried along the flow to the reference frame, as a second proposal."""
    cell_px: Annotated[int, Range(ge=2)] = 24
    """Side of the square cells the proposal is tested in, pixels at working resolution."""
    min_residual_ratio: Annotated[float, Range(ge=1)] = 1.5
    """A cell moves when its mean flow residual under the static fit is this many times the scatter around its own
    mean motion (and above ``min_residual_px``)."""
    min_residual_px: Annotated[float, Range(ge=0)] = 0.3
    """Floor on a moving cell's mean flow residual under the static fit, pixels at working resolution."""
    min_noise_ratio: Annotated[float, Range(ge=0)] = 1.5
    """A moving cell's mean flow residual under the static fit is also at least this many times the median residual
    of the static samples (the flow noise of this pair)."""
    max_residual_px: Annotated[float, Range(gt=0)] = 20.0
    """Residuals are clipped to this length before the test (a few wild flow vectors do not decide), pixels."""
    depth_evidence: bool = True
    """Depth disagreement with the current frame counts as motion too."""
    depth_abs_m: Annotated[float, Range(ge=0)] = 0.05
    depth_rel: Annotated[float, Range(ge=0)] = 0.05
    """Depth disagreement that counts: ``depth_abs_m + depth_rel * depth``, metres."""
    min_depth_fraction: Annotated[float, Range(ge=0, le=1)] = 0.3
    """A cell moves when at least this fraction of its proposed samples disagree in depth."""
    min_cell_samples: Annotated[int, Range(ge=2)] = 8
    """Cells with fewer proposed samples than this are given back to the static layer."""
    min_area: Annotated[float, Range(ge=0, le=1)] = 0.01
    """Area prior: a gated mask covering less than this fraction of the samples is dropped as a whole."""
    max_area: Annotated[float, Range(gt=0, le=1)] = 0.8
    """A gated mask covering more than this fraction of the samples is dropped as a whole: what is left is too little
    to carry the camera motion, and the robust fit of all samples is the better estimate."""
    far_rms_px: Annotated[float, Range(gt=0)] = 0.75
    """When a mask is kept and the fit of what is left still leaves an rms flow residual above this (pixels at working
    resolution; ``inf``: never), what is left may hold part of the movers: the camera motion is fitted again to the
    farther samples (``far_quantile``), the background the movers pass in front of (``far_near_ratio``)."""
    far_quantile: Annotated[float, Range(ge=0, lt=1)] = 0.4
    """See ``far_rms_px``: the samples deeper than this quantile of the depths left are refitted."""
    far_near_ratio: Annotated[float, Range(ge=1)] = 1.1
    """See ``far_rms_px``: the refit is kept when the nearer samples disagree with it, their median flow residual this
    many times what it is under the first fit (they move on their own); otherwise one motion explains near and far
    alike, and the first fit, of all the samples, is the better one."""
    min_shift_sigma: Annotated[float, Range(ge=0)] = 1.0
    """The kept mask stands only when leaving its samples out moves the estimate by at least this many of its
    standard deviations, in this pair or on average over the pairs the mask was carried through (``shift_decay``);
    otherwise the estimate of all samples stands and the mask is dropped (where no mask matters, the front end tracks
    as ``classical`` does). 0: the mask always stands (one estimate fewer per pair)."""
    shift_decay: Annotated[float, Range(ge=0, le=1)] = 0.65
    """See ``min_shift_sigma``: the weight of each earlier pair's shift in the average falls by this factor per pair
    (a mover that pulls the estimate a little, the same way pair after pair, adds up; 0: this pair alone)."""
    min_own_motion_gain: Annotated[float, Range(ge=0)] = 1.0
    """A mask that matters (``min_shift_sigma``) stands only when the camera motion leaves its pixels a photometric
    misfit more than this many times what a rigid motion of their own (fitted to their flow) leaves: static structure
    the gate takes for a mover (flow gone wrong at occlusion boundaries or in blur) is explained by the camera at least
    as well as by a motion of its own, a mover is not. 0: no test. Only masks that move the estimate by less than
    ``own_motion_max_sigma`` are tested."""
    own_motion_max_sigma: Annotated[float, Range(gt=0)] = 5.0
    """See ``min_own_motion_gain``: a mask that moves the estimate by this many standard deviations or more stands on
    that alone (a static object pulls the estimate by a standard deviation or two when it is left out; a mover that
    fills the view, or has no texture, pulls it further but its own motion is hard to fit)."""

    def __post_init__(self) -> None:
        validate(self, "frontend.dynamic")


@dataclass
class GateResult:
    """What `gate_dynamic_mask` decided."""

    mask: np.ndarray
    """(h, w) bool, the gated dynamic mask of the reference frame."""
    proposed_fraction: float
    """Fraction of the samples inside the proposal."""
    kept_fraction: float
    """Fraction of the samples inside the gated mask."""
    cells_tested: int
    """Cells (summed over the proposals) with enough proposed samples to be tested."""
    cells_kept: int


def gate_dynamic_mask(proposals: list[np.ndarray], us: np.ndarray, vs: np.ndarray, residual_px: np.ndarray | None,
                      depth_bad: np.ndarray | None, config: DynamicGateConfig) -> GateResult:
    """Keep the cells of each proposal that move on their own (see the module docstring).

    Each proposal (the network's mask, the carried one) is tested on its own, so a carried region that has stopped
    moving cannot dilute a moving one it overlaps. The area prior applies to the union of what is kept.

    Args:
        proposals: (h, w) bool masks on the reference frame, each a proposed dynamic layer.
        us, vs: (N,) int pixel coordinates of the samples on the reference frame.
        residual_px: (N, 2) flow residual of each sample under the static fit (flow target minus the static fit's
            projection), pixels. None: there is no static fit to test against, and every cell with enough proposed
            samples is kept (the area prior still applies).
        depth_bad: (N,) bool, the sample's depth disagrees with the static fit (`depth_disagrees`); None with
            ``residual_px``.
        config: thresholds.

    Returns:
        `GateResult` with the gated (h, w) bool mask.
    """
    if not proposals or any(p.ndim != 2 or p.shape != proposals[0].shape for p in proposals):
        raise ValueError(f"proposals must be (h, w) masks of one size, got {[p.shape for p in proposals]}")
    n = int(us.size)
    untested = residual_px is None or depth_bad is None
    if residual_px is None or depth_bad is None:
        residual_px, depth_bad = np.zeros((n, 2)), np.zeros(n, bool)
    if us.shape != (n,) or vs.shape != (n,) or residual_px.shape != (n, 2) or depth_bad.shape != (n,):
        raise ValueError(f"need us, vs, depth_bad (N,) and residual_px (N, 2), got {us.shape}, {vs.shape}, "
                         f"{depth_bad.shape}, {residual_px.shape}")
    h, w = proposals[0].shape
    c = config.cell_px
    n_cols = -(-w // c)
    n_cells = n_cols * -(-h // c)
    cell = (vs // c) * n_cols + us // c
    length = np.hypot(residual_px[:, 0], residual_px[:, 1])
    r = residual_px * (np.minimum(length, config.max_residual_px) / np.maximum(length, 1e-12))[:, None]
    err = np.minimum(length, config.max_residual_px)
    cell_image = ((np.arange(h) // c)[:, None] * n_cols + (np.arange(w) // c)[None, :])
    outside = ~np.logical_or.reduce(proposals)[vs, us]
    noise = float(np.median(err[outside])) if np.any(outside) else 0.0
    floor = max(config.min_residual_px, config.min_noise_ratio * noise)
    mask = np.zeros((h, w), bool)
    n_tested = n_kept = 0
    for proposal in proposals:
        inside = proposal[vs, us]
        k = cell[inside]
        count = np.bincount(k, minlength=n_cells).astype(np.float64)
        denom = np.maximum(count, 1.0)
        mean_u = np.bincount(k, weights=r[inside, 0], minlength=n_cells) / denom
        mean_v = np.bincount(k, weights=r[inside, 1], minlength=n_cells) / denom
        e_static = np.bincount(k, weights=err[inside], minlength=n_cells) / denom
        scatter = np.hypot(r[inside, 0] - mean_u[k], r[inside, 1] - mean_v[k])
        e_own = np.bincount(k, weights=scatter, minlength=n_cells) / denom
        moves = (e_static > floor) & (e_static > config.min_residual_ratio * e_own)
        if config.depth_evidence:
            bad = np.bincount(k, weights=depth_bad[inside].astype(np.float64), minlength=n_cells) / denom
            moves |= bad >= config.min_depth_fraction
        tested = count >= config.min_cell_samples
        keep = tested if untested else moves & tested
        n_tested += int(tested.sum())
        n_kept += int(keep.sum())
        if keep.any():
            mask |= proposal & keep[cell_image]
    proposed = float(np.count_nonzero(np.logical_or.reduce(proposals)[vs, us])) / max(n, 1)
    kept = float(np.count_nonzero(mask[vs, us])) / max(n, 1)
    if kept < config.min_area or kept > config.max_area or n_kept == 0:
        return GateResult(np.zeros((h, w), bool), proposed, 0.0, n_tested, 0)
    return GateResult(mask, proposed, kept, n_tested, n_kept)


def depth_disagrees(z_pred_m: np.ndarray, z_cur_m: np.ndarray, config: DynamicGateConfig) -> np.ndarray:
    """(N,) bool: the current depth ``z_cur_m`` (N,) metres (0: none) disagrees with the prediction ``z_pred_m`` (N,)."""
    return (z_cur_m > 0) & (np.abs(z_cur_m - z_pred_m) > config.depth_abs_m + config.depth_rel * z_pred_m)
