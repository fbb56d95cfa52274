"""The records of the two-frame front end: a frame ready to be tracked and the estimate between two of them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

__all__ = ["MoverPull", "Odometry", "PreparedFrame", "TrackingQuality"]


class MoverPull(NamedTuple):
    """How far the samples of a moving-object mask pull the estimates, over the pairs it was carried through
    (`cemslam.frontend.moving_objects.mask_matters`), in information form: each pair's shift ``d`` (the twist from
    the estimate without the masked samples to the estimate of all samples) and covariance ``C`` (the former's) as
    ``C^-1 d`` and ``C^-1``, summed with decay."""

    information_shift: np.ndarray
    """(6,) ``sum C^-1 d``, ``d`` ``[v, omega]`` metres, radians."""
    information: np.ndarray
    """(6, 6) ``sum C^-1``."""


@dataclass
class PreparedFrame:
    """A frame at working resolution, ready to be tracked (made by `RgbdOdometry.prepare`)."""

    gray: np.ndarray
    """(h, w) uint8."""
    depth_m: np.ndarray
    """(h, w) float32 metres, 0 = invalid."""
    intrinsics: np.ndarray
    """(4,) ``fx, fy, cx, cy`` at working resolution, pixels."""
    index: int = -1
    timestamp_s: float = 0.0
    """Colour capture time, seconds."""
    rgb: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 3) uint8 RGB at working resolution (for learned flow)."""
    gray_f32: np.ndarray | None = field(default=None, repr=False)
    """(h, w) float32 grey levels (0-255)."""
    grad: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 2) float32 image gradient (d/du, d/dv), grey levels per pixel."""
    interp: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 4) float32 ``[grey, d/du, d/dv, depth]``: what the refinement samples (OpenCV's remap is many times
    faster on 4 channels than on 6)."""
    interp_depth: np.ndarray | None = field(default=None, repr=False)
    """(h, w, 4) float32 ``[depth d/du, depth d/dv, valid, 0]`` (depth gradient in metres per pixel; valid is 1 where
    the depth and its gradient can be interpolated): the refinement's depth-term lookup."""
    dynamic_mask: np.ndarray | None = field(default=None, repr=False)
    """(h, w) bool, True on pixels of independently moving objects (set by the pipeline from the
    ``cemnet2`` front end); None when unknown."""
    mover_pull: MoverPull | None = field(default=None, repr=False)
    """What the mask carried to this frame (``dynamic_mask``) pulled the estimates so far (set by the pipeline with
    the mask); None: no mask carried."""
    depth_timestamp_s: float | None = None
    """Depth capture time, seconds, where the input says it (a TUM folder's ``depth.txt``, a bag's depth messages);
    None: captured with the colour. The refinement's depth term uses it (`depth_time_ratio`)."""
    cache: dict[tuple[Any, ...], Any] = field(default_factory=dict, init=False, repr=False, compare=False)
    """What the front end derives from this frame alone, keyed by what it depends on, kept as long as the frame (a
    keyframe's sample points, reused by every frame tracked against it). `dataclasses.replace` starts a new one."""


@dataclass
class TrackingQuality:
    """Diagnostics of one two-frame estimate."""

    n_points: int = 0
    inlier_ratio: float = 0.0
    rms_residual_px: float = float("nan")
    condition_number: float = float("inf")
    iterations: int = 0
    converged: bool = False
    ok: bool = False
    reason: str = ""
    dynamic_proposed: float = 0.0
    """Fraction of the samples the flow source proposed as moving (``cemnet2``; 0 otherwise)."""
    dynamic_kept: float = 0.0
    """Fraction of the samples left out as moving after the evidence gate (`cemslam.frontend.dynamic_gate`)."""
    mover_shift_sigma: float = float("nan")
    """How far leaving the kept mask out moved the estimate, in its standard deviations (the larger of this pair's
    and the carried sum's; `cemslam.frontend.moving_objects.mask_matters`); nan: not tested."""
    mover_motion_gain: float = float("nan")
    """The kept mask's photometric misfit under the camera motion over that under its own rigid motion
    (`cemslam.frontend.moving_objects.mask_moves`; above ``frontend.dynamic.min_own_motion_gain`` it moves); nan:
    not tested."""
    from_prior: bool = False
    """The refinement from the pair's initial guess left the lower photometric residual and was kept
    (``frontend.prior_start``)."""
    mover_mask_dropped: bool = False
    """The gate kept a mask, but leaving it out did not move the estimate (``frontend.dynamic.min_shift_sigma``) or
    the camera motion explains its pixels as well as a motion of their own (``min_own_motion_gain``): the mask was
    dropped and the estimate is that of all samples."""
    background_fit: bool = False
    """The estimate is the refit on the farther samples (``frontend.dynamic.far_rms_px``): after the gated mask, more
    than one motion was left."""


@dataclass
class Odometry:
    """Relative camera motion between a reference and a current frame."""

    T_ref_cur: np.ndarray
    """(4, 4) maps current-camera points into the reference camera."""
    cov_v_omega: np.ndarray
    """(6, 6) covariance of ``delta`` in ``T_true = T_ref_cur @ exp(delta)``, order ``[v, omega]`` (m, rad)."""
    quality: TrackingQuality
    dynamic_mask: np.ndarray | None = None
    """(h, w) bool at working resolution, True on the *current* frame's pixels of independently moving
    objects (``cemnet2``: the dynamic layer of the reference frame carried along the flow); None when the
    flow source does not segment."""
    reference_dynamic_mask: np.ndarray | None = None
    """(h, w) bool at working resolution, True on the *reference* frame's pixels left out of the estimate as moving
    (after the evidence gate, `cemslam.frontend.dynamic_gate`); None when the flow source does not segment."""
    mover_pull: MoverPull | None = None
    """The pull of the mask's samples summed up to this pair (to carry with ``dynamic_mask``); None: the gate kept no
    mask, or the flow source does not segment."""
