"""Keyframe-to-model alignment: each new keyframe is registered against a TSDF of the earlier keyframes.

Frame-to-frame and frame-to-keyframe tracking drift: every link adds its error. KinectFusion-style systems
instead track against a model fused from everything seen so far, so returning to a place re-anchors the camera
on the surfaces already mapped. This module keeps such a model for the back end, at keyframe rate only:

* `KeyframeModel.integrate` fuses a keyframe's depth into a sparse TSDF (Open3D's tensor `VoxelBlockGrid`,
  depth only: a float32 TSDF and a float32 weight per voxel) at the pose it was aligned to;
* `KeyframeModel.align` ray-casts the model at a predicted camera pose (the front end's chain) and registers the
  keyframe's depth to that synthetic depth with point-to-plane ICP (KinectFusion's projective association,
  `open3d.t.pipelines.odometry.compute_odometry_result_point_to_plane`). It returns the corrected pose or None
  when the model doesn't see enough of the frame, the fit is poor, or the correction is implausibly large.

The pipeline turns consecutive aligned poses into between-factors (`kind="model"`) of the pose graph: a chain of
``inv(T_world_prev_aligned) @ T_world_cur_aligned`` telescopes back to the aligned poses, so the graph follows the
model instead of the accumulated odometry wherever the two disagree by more than their covariances allow.

Measured effect, and the sequence the defaults were tuned on: docs/tuning/backend.md; repeatability and its
cost: docs/tuning/model.md.

Memory is bounded by ``max_blocks``: when the model holds more blocks than that, it is cleared and restarted from
the current keyframe (a local model on long explorations; in a room-sized scene the bound is never reached).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from cemslam.geometry.lie import check_pose, rotation_angle_deg, se3_inv
from cemslam.validation import Length, Range, validate

log = logging.getLogger(__name__)

_RANGE_MAP_DOWN_FACTOR = 8
"""Open3D's ray cast estimates each pixel's depth range on a map this many times coarser than the image."""
_FRAGMENT_CELLS = 16
"""Side of the range-map fragments Open3D 0.20's ray cast splits each block's screen rectangle into, cells."""
_CUBE_CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float64)
"""(8, 3) corners of the unit cube."""


_Positive = Annotated[float, Range(gt=0, finite=True)]
"""A size, threshold or standard deviation: a finite number > 0."""
_Count = Annotated[int, Range(ge=1)]
"""A count: an integer >= 1."""


@dataclass
class ModelTrackingConfig:
    """Settings of `KeyframeModel` and of the model factors the pipeline adds.

    Attributes:
        enabled: Align every keyframe to the model and add a model factor.
        voxel_m: TSDF voxel size, metres (2 cm: as accurate as 1 cm, and cheaper; docs/tuning/backend.md#voxel_m).
        block_resolution: Voxels per block side (Open3D's voxel block grid).
        initial_blocks: Hash map capacity allocated up front (it grows on demand).
        max_blocks: Memory bound: above this many blocks the model is cleared and restarted (each block costs
            ``block_resolution**3 * 8`` bytes, 4 KiB at 8: 80 MiB at 20000; the 7-Scenes room needs ~11,100 with 1 cm
            voxels, ~2,900 with 2 cm).
        depth_max_m: Depth beyond this is not integrated nor tracked, metres.
        trunc_voxels: TSDF truncation distance in voxels.
        weight_threshold: Voxels fused fewer times than this are not ray-cast (capped by the number of keyframes
            integrated so far).
        iterations: Point-to-plane ICP iterations per pyramid level, passed to Open3D's
            ``rgbd_odometry_multi_scale`` as its ``criteria_list`` (its default is 10, 5, 3).
        max_correspondence_m: Projective associations farther apart than this are outliers, metres.
        huber_m: Huber threshold of the point-to-plane residual, metres.
        min_fitness: Fraction of the keyframe's valid pixels that must find a model point. 0.6 keeps the model
            out of scenes where much of the view moves (people walking through it: there the model and the chain
            it is tested against both follow the people). Measured effect: docs/tuning/gating.md.
        max_correction_m: Reject an alignment that moves the prediction more than this, metres.
        max_correction_deg: Reject an alignment that rotates the prediction more than this, degrees.
        sigma_trans_m: Standard deviation of each translation component of a model factor, metres (the factor's
            covariance is then calibrated online against the front-end chain, ``gating.calibrate``).
        sigma_rot_deg: Standard deviation of each rotation component of a model factor, degrees. The depth-only
            alignment pins rotation far less well than translation, and tighter values raise the per-frame rotation
            error. Measured effect: docs/tuning/gating.md.
        integration_pixel_offset: Pixels added to ``cx`` and ``cy`` when integrating (not when ray-casting or
            aligning), and
        integration_voxel_offset: voxels added to the integration pose's translation along each world axis:
            together they undo two convention mismatches between Open3D 0.20's TSDF integration and its ray cast
            (which the alignment uses), half a pixel and half a voxel. The defaults (0.5, -0.5) make the model
            geometrically consistent: without them it drifts on exact synthetic data (0 and 0 suits 7-Scenes' ground
            truth, a TSDF tracker's own). Measured effect: docs/tuning/model.md, docs/tuning/gating.md.
        min_width: The pipeline skips the model when the working image is narrower than this, pixels: at
            160x120 that inconsistency (~1.5 cm) exceeds the front end's own error. Measured effect:
            docs/tuning/backend.md.
        every_frame: Also align every frame between keyframes to the model (nothing is fused; the frame gets a model
            factor from its keyframe when the keyframe is the model's last fused one). KinectFusion-style per-frame
            tracking at roughly half the frame rate. Off by default; measured effect: docs/tuning/backend.md.
    """

    enabled: bool = True
    voxel_m: _Positive = 0.02
    block_resolution: _Count = 8
    initial_blocks: _Count = 4000
    max_blocks: _Count = 20000
    depth_max_m: _Positive = 3.0
    trunc_voxels: _Positive = 8.0
    weight_threshold: Annotated[float, Range(ge=0)] = 3.0
    iterations: Annotated[list[int], Length(1), Range(ge=1)] = field(default_factory=lambda: [10, 5, 3])
    max_correspondence_m: _Positive = 0.03
    huber_m: _Positive = 0.025
    min_fitness: Annotated[float, Range(ge=0, le=1)] = 0.6
    max_correction_m: _Positive = 0.1
    max_correction_deg: _Positive = 5.0
    sigma_trans_m: _Positive = 0.005
    sigma_rot_deg: _Positive = 1.5
    integration_pixel_offset: Annotated[float, Range(finite=True)] = 0.5
    integration_voxel_offset: Annotated[float, Range(finite=True)] = -0.5
    min_width: Annotated[int, Range(ge=0)] = 320
    every_frame: bool = False

    def __post_init__(self) -> None:
        validate(self, "model")
        self.iterations = list(self.iterations)

    def covariance_v_omega(self) -> np.ndarray:
        """(6, 6) covariance of a model factor, cemslam order ``[v (m), omega (rad)]``."""
        s = np.array([self.sigma_trans_m] * 3 + [np.radians(self.sigma_rot_deg)] * 3)
        return np.diag(s**2)


@dataclass
class ModelAlignment:
    """The result of `KeyframeModel.align`.

    Attributes:
        T_world_cam: (4, 4) float64 aligned camera-to-world pose (translation in metres).
        fitness: Fraction of the frame's valid pixels associated with the model.
        inlier_rmse_m: RMS point-to-plane residual of the associations, metres.
        correction_m: How far the alignment moved the prediction, metres.
        correction_deg: How far it rotated it, degrees.
    """

    T_world_cam: np.ndarray
    fitness: float
    inlier_rmse_m: float
    correction_m: float
    correction_deg: float


def _check_depth(depth_m: np.ndarray) -> np.ndarray:
    d = np.asarray(depth_m)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth_m must be a non-empty (H, W) array of metres, got shape {d.shape}")
    return np.ascontiguousarray(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), dtype=np.float32)


def _intrinsic_matrix(intrinsics: np.ndarray) -> np.ndarray:
    k = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
    if k.shape != (4,) or not np.all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
        raise ValueError(f"intrinsics must be (4,) fx, fy, cx, cy in pixels with fx, fy > 0, got {intrinsics!r}")
    return np.array([[k[0], 0.0, k[2]], [0.0, k[1], k[3]], [0.0, 0.0, 1.0]])


class KeyframeModel:
    """A sparse TSDF of the keyframes integrated so far, and point-to-plane alignment against it.

    Renders and alignments are repeatable: the same calls give bit-identical depths and poses, so two runs of a
    sequence give the same trajectory (`_reserve_range_map`, `_one_thread`; measured: docs/tuning/model.md).
    """

    def __init__(self, config: ModelTrackingConfig | None = None) -> None:
        import open3d as o3d  # imported here: only runs that use the model pay for it

        self.config = config or ModelTrackingConfig()
        self._o3d = o3d
        self._device = o3d.core.Device("CPU:0")
        self._vbg = self._new_grid()
        self._range_fragments = 0
        """Fragments Open3D's range-map buffer of ``_vbg`` is known to hold at least (see `_reserve_range_map`)."""
        self.n_integrated = 0
        """Keyframes fused into the current model (since the last restart)."""
        self.n_restarts = 0
        self.last_reject: str | None = None
        """Why the last `align` returned None: ``"empty"``, ``"fitness"`` (the model sees too little of the frame,
        or Open3D's system was singular) or ``"correction"``; None after an accepted alignment."""

    def _new_grid(self) -> object:
        o3c = self._o3d.core
        c = self.config
        return self._o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
            voxel_size=float(c.voxel_m), block_resolution=int(c.block_resolution),
            block_count=int(c.initial_blocks), device=self._device)

    def _quiet(self) -> object:
        """Context that keeps Open3D's informational messages and warnings off the console (errors still raise)."""
        return self._o3d.utility.VerbosityContextManager(self._o3d.utility.VerbosityLevel.Error)

    @property
    def threads(self) -> int:
        """Open3D's thread limit (process-wide)."""
        return int(self._o3d.utility.get_max_threads())

    def set_threads(self, n: int) -> None:
        """Run Open3D on at most ``n`` threads from now on (process-wide; the alignment always uses one)."""
        if n < 1:
            raise ValueError(f"threads must be >= 1, got {n}")
        self._o3d.utility.set_max_threads(int(n))

    @contextlib.contextmanager
    def _one_thread(self) -> Iterator[None]:
        """Context that runs Open3D on one thread: its ICP sums the normal equations in a parallel reduction whose
        float32 result depends on the thread schedule, so only a serial one gives the same pose every time."""
        utility = self._o3d.utility
        previous = utility.get_max_threads()
        utility.set_max_threads(1)
        try:
            yield
        finally:
            utility.set_max_threads(previous)

    @property
    def block_bytes(self) -> int:
        """Memory of the voxel data of the active blocks, bytes (float32 TSDF + float32 weight)."""
        return self.n_blocks * int(self.config.block_resolution) ** 3 * 8

    @property
    def n_blocks(self) -> int:
        """Active voxel blocks of the model."""
        return int(self._vbg.hashmap().size())

    def _image(self, depth_m: np.ndarray) -> object:
        return self._o3d.t.geometry.Image(self._o3d.core.Tensor(_check_depth(depth_m)))

    def _camera(self, intrinsics: np.ndarray, T_world_cam: np.ndarray) -> tuple[object, object]:
        """Open3D's (3, 3) intrinsic matrix and its extrinsic, ``T_cam_world`` (world to camera, by name)."""
        o3c = self._o3d.core
        return o3c.Tensor(_intrinsic_matrix(intrinsics)), o3c.Tensor(se3_inv(check_pose("T_world_cam", T_world_cam)))

    def integrate(self, depth_m: np.ndarray, intrinsics: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Fuse one keyframe's depth into the model.

        Args:
            depth_m: (H, W) float32 depth, metres, 0 = invalid.
            intrinsics: (4,) ``fx, fy, cx, cy`` of that image, pixels.
            T_world_cam: (4, 4) camera-to-world pose of the frame (metres).
        """
        c = self.config
        k = np.asarray(intrinsics, dtype=np.float64).reshape(-1).copy()
        if k.shape == (4,):
            k[2:] += float(c.integration_pixel_offset)
        depth = self._image(depth_m)
        T_integrate = check_pose("T_world_cam", T_world_cam).copy()
        T_integrate[:3, 3] += float(c.integration_voxel_offset) * float(c.voxel_m)
        K, extrinsic = self._camera(k, T_integrate)
        if self.n_blocks > c.max_blocks:
            log.info("keyframe model: %d blocks > model.max_blocks=%d; restarting the model", self.n_blocks,
                     c.max_blocks)
            self._vbg = self._new_grid()
            self._range_fragments = 0
            self.n_integrated = 0
            self.n_restarts += 1
        coords = self._vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1.0, float(c.depth_max_m),
                                                            float(c.trunc_voxels))
        self._vbg.integrate(coords, depth, K, extrinsic, 1.0, float(c.depth_max_m), float(c.trunc_voxels))
        self.n_integrated += 1

    def _range_fragments_bound(self, coords: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray, width: int,
                               height: int) -> int:
        """An upper bound on the range-map fragments Open3D's ray cast of these blocks takes.

        Open3D projects the eight corners of each block (those in front of the camera) onto a range map
        ``_RANGE_MAP_DOWN_FACTOR`` times coarser than the image, clips their bounding rectangle to it and splits the
        rectangle into fragments of ``_FRAGMENT_CELLS`` cells a side; here each rectangle is widened by a cell on
        every side against rounding, and a block reaching within 1 mm of the camera plane counts as the whole map.

        Args:
            coords: (N, 3) int block coordinates.
            K: (3, 3) intrinsic matrix, pixels.
            T_cam_world: (4, 4) world-to-camera transform (metres).
            width, height: image size, pixels.
        """
        h_down, w_down = height // _RANGE_MAP_DOWN_FACTOR, width // _RANGE_MAP_DOWN_FACTOR
        if len(coords) == 0 or h_down == 0 or w_down == 0:
            return 0
        block_m = float(self.config.voxel_m) * int(self.config.block_resolution)
        corners = (coords[:, None, :].astype(np.float64) + _CUBE_CORNERS) * block_m  # (N, 8, 3) world, metres
        p_cam = corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = p_cam[..., 2]
        near = (z.min(axis=1) < 1e-3) & (z.max(axis=1) > -1e-3)  # projections unbounded: the whole map
        front = z.min(axis=1) >= 1e-3
        zf = z[front]
        u = (K[0, 0] * p_cam[front, :, 0] / zf + K[0, 2]) / _RANGE_MAP_DOWN_FACTOR
        v = (K[1, 1] * p_cam[front, :, 1] / zf + K[1, 2]) / _RANGE_MAP_DOWN_FACTOR
        u_min = np.maximum(np.floor(u.min(axis=1)) - 1, 0)
        u_max = np.minimum(np.ceil(u.max(axis=1)) + 1, w_down - 1)
        v_min = np.maximum(np.floor(v.min(axis=1)) - 1, 0)
        v_max = np.minimum(np.ceil(v.max(axis=1)) + 1, h_down - 1)
        seen = (u_min < u_max) & (v_min < v_max)
        n_u = np.ceil((u_max - u_min + 1)[seen] / _FRAGMENT_CELLS)
        n_v = np.ceil((v_max - v_min + 1)[seen] / _FRAGMENT_CELLS)
        whole_map = -(-h_down // _FRAGMENT_CELLS) * -(-w_down // _FRAGMENT_CELLS)
        return int(np.sum(n_u * n_v)) + int(np.count_nonzero(near)) * whole_map

    def _reserve_range_map(self, n_fragments: int) -> None:
        """Grow Open3D's range-map buffer so that a ray cast taking ``n_fragments`` fragments is complete.

        Open3D 0.20's `VoxelBlockGrid.ray_cast` splits the screen rectangle of each block into fragments of the
        range map (`_range_fragments_bound`), in a buffer that it enlarges only after a call that overflowed it;
        the fragments past its end are dropped in thread order, so such a call (the first on a grid, or one that
        needs more than any before it) renders random holes. A throw-away cast of copies of one block that takes
        one fragment each grows the buffer beforehand (at least doubling it, so a few times per grid).

        Args:
            n_fragments: Upper bound on the fragments the next ray cast takes.
        """
        needed = n_fragments + 1  # Open3D drops a fragment once the count reaches the buffer size
        if needed <= self._range_fragments:
            return
        n_copies = max(needed, 2 * self._range_fragments)
        o3c = self._o3d.core
        # Block (0, 0, 0) centred on the axis of a 16x16 camera, one block size beyond 1 m: a 2x2 range map.
        size = 2 * _RANGE_MAP_DOWN_FACTOR
        half_block_m = 0.5 * float(self.config.voxel_m) * int(self.config.block_resolution)
        T_cam_world = np.eye(4)
        T_cam_world[:3, 3] = [-half_block_m, -half_block_m, 1.0 + half_block_m]
        K = np.array([[size, 0.0, size / 2], [0.0, size, size / 2], [0.0, 0.0, 1.0]])
        with self._quiet():
            self._vbg.ray_cast(block_coords=o3c.Tensor(np.zeros((n_copies, 3), np.int32)), intrinsic=o3c.Tensor(K),
                               extrinsic=o3c.Tensor(T_cam_world), width=size, height=size, render_attributes=["depth"],
                               depth_scale=1.0, depth_min=0.1, depth_max=float(self.config.depth_max_m),
                               weight_threshold=1.0, trunc_voxel_multiplier=float(self.config.trunc_voxels),
                               range_map_down_factor=_RANGE_MAP_DOWN_FACTOR)
        self._range_fragments = n_copies

    def render_depth(self, intrinsics: np.ndarray, T_world_cam: np.ndarray, width: int, height: int,
                     depth_hint_m: np.ndarray | None = None) -> np.ndarray:
        """Ray-cast the model's depth seen from ``T_world_cam``.

        The result depends only on the model and the arguments: the same call gives the same depth every time
        (`_reserve_range_map`).

        Args:
            intrinsics: (4,) ``fx, fy, cx, cy`` of the rendered image, pixels.
            T_world_cam: (4, 4) camera-to-world pose to render from.
            width, height: image size, pixels.
            depth_hint_m: optional (height, width) depth of the frame at that pose, metres: only the blocks in
                its frustum are ray-cast (faster); without it, every block is.

        Returns:
            (height, width) float32 depth, metres, 0 where the ray hits nothing.
        """
        c = self.config
        if self.n_integrated == 0:
            return np.zeros((height, width), np.float32)
        K, extrinsic = self._camera(intrinsics, T_world_cam)
        if depth_hint_m is not None:
            coords = self._vbg.compute_unique_block_coordinates(self._image(depth_hint_m), K, extrinsic, 1.0,
                                                                float(c.depth_max_m), float(c.trunc_voxels))
        else:  # the hash map's key buffer also holds its unused slots
            hashmap = self._vbg.hashmap()
            coords = hashmap.key_tensor()[hashmap.active_buf_indices().to(self._o3d.core.int64)]
        self._reserve_range_map(self._range_fragments_bound(coords.numpy(), K.numpy(), extrinsic.numpy(), int(width),
                                                            int(height)))
        weight = float(min(c.weight_threshold, self.n_integrated))
        with self._quiet():  # Open3D logs each growth of its range-map buffer
            result = self._vbg.ray_cast(block_coords=coords, intrinsic=K, extrinsic=extrinsic, width=int(width),
                                        height=int(height), render_attributes=["depth"], depth_scale=1.0,
                                        depth_min=0.1, depth_max=float(c.depth_max_m), weight_threshold=weight,
                                        trunc_voxel_multiplier=float(c.trunc_voxels),
                                        range_map_down_factor=_RANGE_MAP_DOWN_FACTOR)
        d = result["depth"].numpy().reshape(height, width).astype(np.float32)
        d[~np.isfinite(d)] = 0.0
        return d

    def align(self, depth_m: np.ndarray, intrinsics: np.ndarray, T_world_cam_pred: np.ndarray
              ) -> ModelAlignment | None:
        """Register a frame's depth to the model, starting from a predicted pose.

        Args:
            depth_m: (H, W) float32 depth of the frame, metres, 0 = invalid.
            intrinsics: (4,) ``fx, fy, cx, cy``, pixels.
            T_world_cam_pred: (4, 4) predicted camera-to-world pose (e.g. the front end's chain).

        Returns:
            The alignment, or None when the model is empty, sees too little of the frame
            (``min_fitness``), or the correction exceeds ``max_correction_m`` / ``_deg``.
        """
        c = self.config
        depth_m = _check_depth(depth_m)
        T_pred = check_pose("T_world_cam_pred", T_world_cam_pred)
        self.last_reject = "empty"
        if self.n_integrated == 0:
            return None
        h, w = depth_m.shape
        target = self.render_depth(intrinsics, T_pred, w, h, depth_hint_m=depth_m)
        valid = (depth_m > 0) & (depth_m < c.depth_max_m)
        n_valid = int(np.count_nonzero(valid))
        overlap = np.count_nonzero(valid & (target > 0)) / max(n_valid, 1)
        if overlap < c.min_fitness:
            self.last_reject = "fitness"  # the model sees too little of this view (new ground)
            log.debug("keyframe model: the model sees %.2f of the frame's valid pixels (< min_fitness)", overlap)
            return None
        o3d, o3c = self._o3d, self._o3d.core
        td = o3d.t.pipelines.odometry
        K = o3c.Tensor(_intrinsic_matrix(intrinsics))

        def rgbd(d: np.ndarray) -> object:  # point-to-plane uses depth only; the colour is a placeholder
            return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(np.zeros_like(d))),
                                            o3d.t.geometry.Image(o3c.Tensor(d)))

        # Source: the frame; target: the model seen from the prediction. T_pred_cam maps the frame into that view.
        try:
            with self._one_thread():
                res = td.rgbd_odometry_multi_scale(
                    rgbd(depth_m), rgbd(target), K, o3c.Tensor(np.eye(4)), 1.0, float(c.depth_max_m),
                    [td.OdometryConvergenceCriteria(int(k)) for k in c.iterations], td.Method.PointToPlane,
                    td.OdometryLossParams(float(c.max_correspondence_m), float(c.huber_m)))
        except RuntimeError as e:  # Open3D raises on a singular system, e.g. no associations at all
            self.last_reject = "fitness"
            log.debug("keyframe model: alignment failed (%s)", e)
            return None
        T = res.transformation.numpy().astype(np.float64)
        # Open3D's fitness is associations over all pixels; make it a fraction of the frame's valid ones.
        fitness = float(res.fitness) * depth_m.size / max(n_valid, 1)
        dist = float(np.linalg.norm(T[:3, 3]))
        ang = rotation_angle_deg(T[:3, :3])
        if fitness < c.min_fitness:
            self.last_reject = "fitness"
        elif not np.all(np.isfinite(T)) or dist > c.max_correction_m or ang > c.max_correction_deg:
            self.last_reject = "correction"
        else:
            self.last_reject = None
        if self.last_reject is not None:
            log.debug("keyframe model: alignment rejected (fitness %.2f, correction %.3f m %.2f deg)",
                      fitness, dist, ang)
            return None
        return ModelAlignment(T_pred @ T, fitness, float(res.inlier_rmse), dist, ang)
