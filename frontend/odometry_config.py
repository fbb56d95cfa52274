"""`OdometryConfig`: the settings of the two-frame front end (``[frontend]`` of a run config)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, ClassVar

from cemslam.frontend.dynamic_gate import DynamicGateConfig
from cemslam.frontend.flow_classical import ClassicalFlowConfig
from cemslam.frontend.registry import FRONTEND_METHODS
from cemslam.validation import Choice, Range, validate

__all__ = ["ROBUST_KERNELS", "OdometryConfig"]

ROBUST_KERNELS = ("huber", "cauchy", "none")
"""The IRLS kernels of ``OdometryConfig.robust``."""


@dataclass
class OdometryConfig:
    """Settings of the two-frame front end."""

    RENAMED_KEYS: ClassVar[dict[str, str]] = {"flow_source": "method", "min_depth_m": "depth_min_m",
                                              "max_depth_m": "depth_max_m"}
    """Old key -> new key (`cemslam.renamed_keys`): ``flow_source`` chose the whole front end, flow or none; the depth
    limits have one spelling."""

    max_width: Annotated[int, Range(ge=32)] = 320
    """Working resolution: images wider than this are shrunk by the integer factor ``round(W / max_width)``
    (640x480 -> 320x240; 320x240 stays as it is)."""
    method: Annotated[str, Choice(*FRONTEND_METHODS)] = "classical"
    """The front end: ``classical`` (OpenCV DIS flow), ``cemnet`` (the learned Net_OF's flow) or ``cemnet2``
    (CeMNet^2: Net_OF + the static/dynamic Net_SEG; pixels of the dynamic layer are left out of the
    estimate and reported as `Odometry.dynamic_mask`), each flow fed to the motion-field estimate and the
    refinement; or ``open3d_legacy`` / ``open3d_tensor``, Open3D's hybrid RGB-D odometry, which computes no flow
    (the peers of `cemslam bench`; see `cemslam.frontend.odometry_open3d`)."""
    cemnet2_flow: Annotated[str, Choice("classical", "network")] = "classical"
    """The flow the ``cemnet2`` estimate uses: ``classical`` (DIS, the ``flow`` settings) or ``network`` (Net_OF's,
    the paper's). Net_SEG segments on Net_OF's flow either way. Measured effect: docs/cemnet2.md."""
    checkpoint: str = ""
    """Checkpoint for ``method = "cemnet"`` / ``"cemnet2"`` (empty: the one bundled with the package)."""
    flow: ClassicalFlowConfig = field(default_factory=ClassicalFlowConfig)
    """Classical flow settings."""
    dynamic: DynamicGateConfig = field(default_factory=DynamicGateConfig)
    """How a proposed moving-object mask (``cemnet2``) is checked against the geometry before it is used."""
    pixel_stride: Annotated[int, Range(ge=1)] = 4
    """Use every n-th pixel (in x and y) of the working image in the WLS; the fit's cost is proportional to the
    number of points (stride 4: ~4,000 at 320x240). Measured effect: docs/tuning/frontend.md."""
    depth_min_m: Annotated[float, Range(gt=0)] = 0.1
    """Reference depths below this are ignored, metres."""
    depth_max_m: Annotated[float, Range(gt=0)] = 6.0
    """Reference depths above this are ignored, metres."""
    border_px: Annotated[int, Range(ge=0)] = 4
    """Pixels this close to the border (working resolution), or whose flow leaves it, are ignored."""
    robust: Annotated[str, Choice(*ROBUST_KERNELS)] = "huber"
    """IRLS kernel on the flow residual norm: ``huber`` | ``cauchy`` | ``none``."""
    robust_k_px: Annotated[float, Range(gt=0)] = 1.0
    """Kernel width, pixels at working resolution."""
    max_iterations: Annotated[int, Range(ge=1)] = 15
    """Gauss-Newton iterations at most."""
    tol: Annotated[float, Range(gt=0)] = 3e-4
    """Stop when the update's norm (metres + radians) is below this (0.3 mm, 0.02 degrees)."""
    depth_check: bool = True
    """Drop points whose warped depth disagrees with the current frame's depth (occlusion, motion)."""
    depth_check_abs_m: Annotated[float, Range(ge=0)] = 0.05
    depth_check_rel: Annotated[float, Range(ge=0)] = 0.05
    """Depth disagreement accepted: ``abs + rel * depth``, metres."""
    min_points: Annotated[int, Range(ge=0)] = 200
    """Fewer usable points than this flags the estimate as failed."""
    min_inlier_ratio: Annotated[float, Range(ge=0, le=1)] = 0.3
    """A smaller fraction of points within ``3 robust_k_px`` flags the estimate as failed."""
    max_condition: Annotated[float, Range(gt=0)] = 1e8
    """A larger condition number of the (equilibrated) normal matrix flags the estimate as failed."""
    photometric_iterations: Annotated[int, Range(ge=0)] = 8
    """Final refinement on the residual flow measured by brightness constancy (0: off): after warping
    with the flow-based estimate the remaining flow is sub-pixel, where the optical-flow constraint
    ``grad(I1) . u = -(I1(warp) - I0)`` measures it better than a dense matcher. Each iteration fits a twist
    to that constraint with the same motion-field matrix ``Q``."""
    photometric_coarse_iterations: Annotated[int, Range(ge=0)] = 4
    """Refinement iterations on the half-resolution images before those at working resolution, for the refinement
    from the prediction (``prior_start``; 0: none): the coarser images widen its basin, for a prediction a few
    pixels off (fast hand-held rotation). Measured effect: docs/tuning/frontend.md."""
    photometric_huber_k: Annotated[float, Range(gt=0)] = 1.345
    """Huber width on the intensity (and depth) residuals, in robust standard deviations (MAD scale)."""
    depth_term: bool = True
    """Add the current frame's depth to the refinement: residual ``D_cur(warp(x)) - Z_warped(x)`` with the
    same motion-field Jacobian (as in hybrid RGB-D odometry). Each term is whitened by its robust scale."""
    depth_weight: Annotated[float, Range(ge=0)] = 4.0
    """Relative weight of the (whitened) depth term against the photometric one. More weight lowers the
    per-frame noise but adds drift to the frame-to-frame chain. Measured effect: docs/tuning/frontend.md."""
    esm_gradient: bool = False
    """Use the mean of the reference and the warped current gradient (ESM) in the photometric Jacobian."""
    refine_flow_inliers: bool = False
    """Run the photometric/depth refinement on the flow stage's IRLS inliers only (flow residual below
    ``3 robust_k_px`` and passing the depth check) instead of on every point: moving objects, which the flow
    stage flags as outliers, then take no part in the refinement either (measured in docs/cemnet2.md)."""
    prior_start: Annotated[str, Choice("learned", "always", "never")] = "learned"
    """Also refine from the pair's initial guess (the motion model's prediction) and keep whichever result leaves the
    lower median photometric residual (`photometric_misfit`): a flow that aliases on periodic texture or fails in
    strong blur puts the flow stage's estimate outside the refinement's basin, where the prediction may still be
    inside it. ``learned``: for the learned flows (``cemnet``, and ``cemnet2`` with ``cemnet2_flow = "network"``);
    ``always``; ``never``. It costs one more refinement per pair. Measured effect: docs/tuning/frontend.md."""
    covariance: Annotated[str, Choice("measured", "inflated")] = "measured"
    """How the refined estimate's covariance is made. ``"measured"``: the refinement's information ``J^T W J``
    divided by two factors measured on each pair (the correlation of neighbouring samples' residuals, and how much
    the photometric and the depth halves of the data disagree beyond their information; see
    `cemslam.frontend.edge_covariance`), inverted, times ``3 + measured_cov_scale (split - 1)``. ``"inflated"``:
    inverted and times ``cov_inflation``, one constant for every sequence. Measured effect:
    docs/tuning/covariance.md."""
    measured_cov_scale: Annotated[float, Range(gt=0)] = 24.0
    """Factor on the ``"measured"`` covariance per unit of split beyond 1: what the two measured factors leave
    unexplained on real sensors, one constant for every real sequence (measured: docs/tuning/covariance.md)."""
    cov_inflation: Annotated[float, Range(gt=0)] = 3000.0
    """Factor on the covariance of the flow fit ``sigma^2 (Q^T W Q)^-1`` (used when the photometric refinement does
    not run) and, with ``covariance = "inflated"``, on the refinement's. Pixel errors are spatially correlated
    and partly systematic (flow bias, RGB/depth misregistration), so the raw value is far too optimistic.
    Measured effect: docs/tuning/frontend.md."""

    def __post_init__(self) -> None:
        validate(self, "frontend")
        if not self.depth_min_m < self.depth_max_m:
            raise ValueError(f"need frontend.depth_min_m < frontend.depth_max_m, got {self.depth_min_m!r} and "
                             f"{self.depth_max_m!r}")
