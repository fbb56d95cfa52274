"""Open3D's RGB-D odometry as a front end: the peers that `cemslam bench` compares against, in our pipeline.

Two methods, selected by ``frontend.method``:

* ``open3d_legacy``: ``o3d.pipelines.odometry.compute_rgbd_odometry`` with
  ``RGBDOdometryJacobianFromHybridTerm`` (photometric + depth, Steinbruecker/Park), the accurate one;
* ``open3d_tensor``: ``o3d.t.pipelines.odometry.rgbd_odometry_multi_scale`` with ``Method.Hybrid``, the
  fast one.

Both are direct methods (no flow): `Open3dOdometry` is a `cemslam.frontend.protocol.FrontEnd` like
`RgbdOdometry` (``prepare``, ``prepare_working``, ``track``, ``track_with_flow``, ``refine``; ``uses_flow``
False) and returns the same `Odometry` records, so the peers run inside the same keyframe logic, pose graph and loop
closure as our own front ends.

Frames: Open3D estimates ``T_target_source``; we pass the current frame as the source and the reference
as the target, so its result is ``T_ref_cur`` (``p_ref = T_ref_cur @ p_cur``).

Covariance: Open3D's 6x6 information matrix (legacy: returned by ``compute_rgbd_odometry``; tensor:
``compute_odometry_information_matrix``) is ``sum_k G_k^T G_k`` over the point correspondences with
``G_k = [-hat(p_k), I]``, ``p_k`` the target (reference) point: the information of a *left* perturbation
``T_true = exp(xi) @ T_ref_cur`` with the tangent ordered ``[omega, v]`` and unit (1 m) point noise. We
reorder it to ``[v, omega]``, invert, move it to our right perturbation (``delta = Ad(T^-1) xi``) and
scale it by ``Open3dOdometryConfig.cov_scale``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Annotated, Any

import cv2
import numpy as np

from cemslam.frontend.edge_covariance import inverse_equilibrated
from cemslam.frontend.odometry import (
    FAIL_COV,
    Odometry,
    OdometryConfig,
    PreparedFrame,
    TrackingQuality,
    shrink,
    working_resolution,
)
from cemslam.frontend.registry import OPEN3D_METHODS
from cemslam.geometry.lie import adjoint, se3_inv
from cemslam.validation import Length, Range, validate

log = logging.getLogger(__name__)

@dataclass
class Open3dOdometryConfig:
    """Settings of the Open3D peers (``frontend.method = "open3d_legacy"`` or ``"open3d_tensor"``).

    The defaults are Open3D's own, except the depth range (4 m for both, the legacy default).
    """

    max_width: Annotated[int, Range(ge=32)] = 640
    """Working resolution: images wider than this are shrunk by ``round(W / max_width)`` (640: 640x480 runs
    at full resolution, as Open3D is normally used)."""
    depth_min_m: Annotated[float, Range(ge=0)] = 0.0
    """Depths below this are ignored, metres (legacy only)."""
    depth_max_m: Annotated[float, Range(gt=0)] = 4.0
    """Depths above this are ignored, metres."""
    legacy_iterations: Annotated[list[int], Length(1), Range(ge=1)] = field(default_factory=lambda: [20, 10, 5])
    """Gauss-Newton iterations per pyramid level, fine to coarse (legacy ``OdometryOption``)."""
    legacy_depth_diff_max_m: Annotated[float, Range(gt=0)] = 0.03
    """Largest depth difference of a correspondence, metres (legacy ``OdometryOption.depth_diff_max``)."""
    tensor_iterations: Annotated[list[int], Length(1), Range(ge=1)] = field(default_factory=lambda: [10, 5, 3])
    """Iterations per pyramid level, fine to coarse (tensor ``OdometryConvergenceCriteria``)."""
    tensor_depth_outlier_trunc_m: Annotated[float, Range(gt=0)] = 0.07
    """Depth residuals beyond this are outliers, metres (tensor ``OdometryLossParams``); also the
    correspondence distance of its information matrix."""
    min_fitness: Annotated[float, Range(ge=0, le=1)] = 0.3
    """An estimate whose fraction of valid current pixels with a correspondence is below this is flagged
    as failed."""
    cov_scale: Annotated[float, Range(gt=0)] = 0.25
    """Variance per unit of Open3D's information (its point noise is 1 m): ``cov = cov_scale * info^-1``.
    Its hundreds of thousands of correspondences are far from independent, so less than 1 calibrates it.
    Measured effect: docs/tuning/frontend.md."""

    def __post_init__(self) -> None:
        validate(self, "open3d")
        if not self.depth_min_m < self.depth_max_m:
            raise ValueError(f"need open3d.depth_min_m < open3d.depth_max_m, got {self.depth_min_m!r} and "
                             f"{self.depth_max_m!r}")


@dataclass
class Open3dFrame(PreparedFrame):
    """A `PreparedFrame` with its Open3D image(s), made once by `Open3dOdometry.prepare`."""

    o3d_rgbd: Any = field(default=None, repr=False)
    """``o3d.geometry.RGBDImage`` (legacy) or ``o3d.t.geometry.RGBDImage`` (tensor)."""
    n_valid: int = 0
    """Pixels with a usable depth."""


def covariance_from_open3d_information(info_omega_v: np.ndarray, T_ref_cur: np.ndarray, scale: float) -> np.ndarray:
    """Our covariance from Open3D's odometry information matrix.

    Args:
        info_omega_v: (6, 6) Open3D information of the left perturbation ``exp(xi) @ T_ref_cur``,
            ``xi = [omega, v]``, in units of (1 m point noise)^-2.
        T_ref_cur: (4, 4) the estimate it belongs to.
        scale: variance per unit of information (``Open3dOdometryConfig.cov_scale``).

    Returns:
        (6, 6) covariance of ``delta`` in ``T_true = T_ref_cur @ exp(delta)``, ``[v, omega]`` (m, rad).

    Raises:
        ValueError: ``info_omega_v`` is not a finite, invertible (6, 6) matrix.
    """
    info = np.asarray(info_omega_v, dtype=np.float64)
    if info.shape != (6, 6) or not np.all(np.isfinite(info)):
        raise ValueError(f"information matrix must be a finite (6, 6) array, got {info.shape}")
    perm = np.array([3, 4, 5, 0, 1, 2])
    info_v_omega = info[np.ix_(perm, perm)]
    try:
        cov_left = inverse_equilibrated(info_v_omega)
    except np.linalg.LinAlgError:
        raise ValueError("information matrix is singular") from None
    A = adjoint(se3_inv(T_ref_cur))  # delta = Ad(T^-1) xi
    cov = scale * (A @ cov_left @ A.T)
    return 0.5 * (cov + cov.T)


class Open3dOdometry:
    """Open3D's RGB-D odometry (legacy hybrid or tensor hybrid), a `cemslam.frontend.protocol.FrontEnd`."""

    uses_flow = False
    """The pipeline computes no flow for this front end (``track_with_flow`` ignores a given one)."""

    def __init__(self, config: OdometryConfig | None = None, o3d_config: Open3dOdometryConfig | None = None) -> None:
        import open3d as o3d

        self.config = config or OdometryConfig(method="open3d_tensor")
        if self.config.method not in OPEN3D_METHODS:
            raise ValueError(f"Open3dOdometry serves frontend.method {OPEN3D_METHODS}, got {self.config.method!r}")
        self.o3d_config = o3d_config or Open3dOdometryConfig()
        self.method = self.config.method
        self._o3d = o3d
        oc = self.o3d_config
        if self.method == "open3d_legacy":
            od = o3d.pipelines.odometry
            self._jacobian = od.RGBDOdometryJacobianFromHybridTerm()
            self._option = od.OdometryOption(
                iteration_number_per_pyramid_level=o3d.utility.IntVector([int(n) for n in oc.legacy_iterations]),
                depth_diff_max=oc.legacy_depth_diff_max_m, depth_min=oc.depth_min_m, depth_max=oc.depth_max_m)
        else:
            td = o3d.t.pipelines.odometry
            self._criteria = [td.OdometryConvergenceCriteria(int(n)) for n in oc.tensor_iterations]
            self._params = td.OdometryLossParams(depth_outlier_trunc=oc.tensor_depth_outlier_trunc_m)
        self._intrinsics_cache: dict[tuple[float, ...], Any] = {}

    # ------------------------------------------------------------------ frames

    def prepare(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                timestamp_s: float = 0.0, depth_timestamp_s: float | None = None) -> Open3dFrame:
        """Convert a full-resolution frame to the working resolution and make its Open3D image.

        Args:
            rgb: (H, W, 3) uint8 RGB, or (h, w, 3) already at the working size (decoded smaller).
            depth_m: (H, W) float32 metres, 0 = invalid.
            intrinsics: (4,) ``fx, fy, cx, cy`` of the full-resolution image, pixels.
        """
        depth, Ks, f = working_resolution(rgb, depth_m, intrinsics, self.o3d_config.max_width)
        depth = np.ascontiguousarray(depth)
        rgb = shrink(rgb, f, depth.shape)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        return self.prepare_working(gray, depth, Ks, index, timestamp_s, np.ascontiguousarray(rgb), depth_timestamp_s)

    def prepare_working(self, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, index: int = -1,
                        timestamp_s: float = 0.0, rgb: np.ndarray | None = None,
                        depth_timestamp_s: float | None = None) -> Open3dFrame:
        """An `Open3dFrame` from images already at working resolution (e.g. a stored keyframe).

        Args:
            gray: (h, w) uint8; depth_m: (h, w) float32 metres (0 = invalid); intrinsics: (4,) at that size;
            rgb: (h, w, 3) uint8 or None (the tensor method then uses the grey image on all channels).
        """
        if gray.ndim != 2 or gray.dtype != np.uint8 or depth_m.shape != gray.shape:
            raise ValueError(f"need (h, w) uint8 gray and depth of the same size, got {gray.shape} {gray.dtype}, "
                             f"{depth_m.shape}")
        o3d = self._o3d
        depth = np.ascontiguousarray(depth_m, dtype=np.float32)
        oc = self.o3d_config
        if self.method == "open3d_legacy":
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(gray)), o3d.geometry.Image(depth), depth_scale=1.0,
                depth_trunc=oc.depth_max_m, convert_rgb_to_intensity=True)
        else:
            colour = rgb if rgb is not None else np.repeat(gray[:, :, None], 3, axis=2)
            rgbd = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(colour)),
                                            o3d.t.geometry.Image(depth))
        n_valid = int(np.count_nonzero((depth > max(oc.depth_min_m, 0.0)) & (depth <= oc.depth_max_m)))
        return Open3dFrame(gray=gray, depth_m=depth, intrinsics=np.asarray(intrinsics, dtype=np.float64), index=index,
                           timestamp_s=timestamp_s, rgb=rgb, depth_timestamp_s=depth_timestamp_s, o3d_rgbd=rgbd,
                           n_valid=n_valid)

    # ------------------------------------------------------------------ tracking

    def track(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur_init: np.ndarray | None = None) -> Odometry:
        """Estimate the camera motion from ``ref`` to ``cur`` with Open3D.

        Args:
            ref, cur: frames made by `prepare` / `prepare_working` of this object, of one size.
            T_ref_cur_init: (4, 4) initial guess (identity if None).

        Returns:
            `Odometry` (``quality.ok`` False on failure: the pose is then the initial guess with a large
            covariance). ``quality.inlier_ratio`` is the fraction of the current frame's valid pixels with
            a correspondence.
        """
        if not isinstance(ref, Open3dFrame) or not isinstance(cur, Open3dFrame):
            raise ValueError("frames must come from Open3dOdometry.prepare / prepare_working")
        if ref.gray.shape != cur.gray.shape:
            raise ValueError(f"frames differ in size: {ref.gray.shape} vs {cur.gray.shape}")
        T_init = np.eye(4) if T_ref_cur_init is None else np.asarray(T_ref_cur_init, dtype=np.float64)
        if T_init.shape != (4, 4):
            raise ValueError(f"T_ref_cur_init must be (4, 4), got {T_init.shape}")
        if self.method == "open3d_legacy":
            ok, T, info, rmse = self._legacy(ref, cur, T_init)
        else:
            ok, T, info, rmse = self._tensor(ref, cur, T_init)
        n_corr = max(0.0, float(info[3, 3]) - (1.0 if self.method == "open3d_legacy" else 0.0))
        q = TrackingQuality(n_points=int(n_corr), inlier_ratio=n_corr / max(cur.n_valid, 1),
                            rms_residual_px=rmse, iterations=int(sum(self._iterations())), converged=ok)
        if not ok or not np.all(np.isfinite(T)):
            q.reason = "Open3D odometry reported no solution"
            return Odometry(T_init, FAIL_COV.copy(), q)
        if q.inlier_ratio < self.o3d_config.min_fitness:
            q.reason = f"fitness {q.inlier_ratio:.2f} < {self.o3d_config.min_fitness}"
            return Odometry(T, FAIL_COV.copy(), q)
        try:
            cov = covariance_from_open3d_information(info, T, self.o3d_config.cov_scale)
        except ValueError as e:
            q.reason = f"degenerate geometry ({e})"
            return Odometry(T, FAIL_COV.copy(), q)
        q.condition_number = float(np.linalg.cond(info))
        q.ok = True
        return Odometry(T, cov, q)

    def track_with_flow(self, ref: PreparedFrame, cur: PreparedFrame, flow: np.ndarray | None,
                        T_ref_cur_init: np.ndarray | None = None, dynamic_mask: np.ndarray | None = None) -> Odometry:
        """`track`; ``flow`` and ``dynamic_mask`` are ignored (Open3D's odometry is direct)."""
        return self.track(ref, cur, T_ref_cur_init)

    def refine(self, ref: PreparedFrame, cur: PreparedFrame, T_ref_cur_init: np.ndarray) -> Odometry:
        """`track` from a good initial guess (keyframe edges): Open3D has no separate refinement stage."""
        return self.track(ref, cur, T_ref_cur_init)

    # ------------------------------------------------------------------ internals

    def _iterations(self) -> list[int]:
        oc = self.o3d_config
        return list(oc.legacy_iterations if self.method == "open3d_legacy" else oc.tensor_iterations)

    def _intrinsics(self, frame: Open3dFrame) -> Any:
        fx, fy, cx, cy = (float(v) for v in frame.intrinsics)
        h, w = frame.gray.shape
        key = (fx, fy, cx, cy, float(w), float(h))
        if key not in self._intrinsics_cache:
            o3d = self._o3d
            if self.method == "open3d_legacy":
                self._intrinsics_cache[key] = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
            else:
                self._intrinsics_cache[key] = o3d.core.Tensor(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]))
        return self._intrinsics_cache[key]

    def _legacy(self, ref: Open3dFrame, cur: Open3dFrame, T_init: np.ndarray
                ) -> tuple[bool, np.ndarray, np.ndarray, float]:
        ok, T, info = self._o3d.pipelines.odometry.compute_rgbd_odometry(
            cur.o3d_rgbd, ref.o3d_rgbd, self._intrinsics(ref), T_init, self._jacobian, self._option)
        return bool(ok), np.asarray(T, dtype=np.float64), np.asarray(info, dtype=np.float64), float("nan")

    def _tensor(self, ref: Open3dFrame, cur: Open3dFrame, T_init: np.ndarray
                ) -> tuple[bool, np.ndarray, np.ndarray, float]:
        o3d = self._o3d
        td = o3d.t.pipelines.odometry
        oc = self.o3d_config
        K = self._intrinsics(ref)
        try:
            res = td.rgbd_odometry_multi_scale(cur.o3d_rgbd, ref.o3d_rgbd, K, o3d.core.Tensor(T_init), 1.0,
                                               oc.depth_max_m, self._criteria, td.Method.Hybrid, self._params)
            T = res.transformation.numpy().astype(np.float64)
            info = td.compute_odometry_information_matrix(
                cur.o3d_rgbd.depth, ref.o3d_rgbd.depth, K, res.transformation, oc.tensor_depth_outlier_trunc_m,
                1.0, oc.depth_max_m).numpy().astype(np.float64)
        except RuntimeError as e:  # Open3D raises on e.g. an empty correspondence set
            log.debug("Open3D tensor odometry failed: %s", e)
            return False, T_init, np.eye(6), float("nan")
        return bool(res.fitness > 0), T, info, float(res.inlier_rmse)
