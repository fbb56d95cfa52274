"""Dense maps from posed RGB-D frames: a TSDF mesh (Open3D) or a fast voxel-downsampled point cloud.

Frames are ``(rgb, depth_m, T_world_cam)`` tuples: ``rgb`` (H, W, 3) uint8 RGB order, ``depth_m`` (H, W)
float z-depth in metres (0 / non-finite = no reading), ``T_world_cam`` (4, 4) camera-to-world
(``p_world = T_world_cam @ p_cam``, see `cemslam.geometry.lie`). Camera convention: x right, y down, z forward,
pixel ``(u, v)`` (integer centres) looks along ``[(u - cx) / fx, (v - cy) / fy, 1]`` (Open3D's too).
A frame may carry a fourth element, ``mask`` (H, W) bool: True on pixels left out of the map (e.g. moving
objects segmented by the front end).
"""

from __future__ import annotations

import functools
import logging
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import open3d as o3d

from cemslam.errors import CemslamError
from cemslam.geometry.lie import check_pose, se3_inv

logger = logging.getLogger(__name__)

FrameTuple = tuple[np.ndarray, np.ndarray, np.ndarray]
"""``(rgb (H, W, 3) uint8, depth_m (H, W) float metres, T_world_cam (4, 4))``."""


def _check_common(
    intrinsics: np.ndarray | tuple[float, ...] | list[float], width: int, height: int, voxel_m: float
) -> np.ndarray:
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
    if K.shape != (4,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[1] <= 0:
        raise ValueError(f"intrinsics must be (4,) finite [fx, fy, cx, cy] with fx, fy > 0, got {intrinsics!r}")
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise ValueError(f"width/height must be positive integers, got {width}x{height}")
    if not np.isfinite(voxel_m) or voxel_m <= 0:
        raise ValueError(f"voxel_m must be > 0, got {voxel_m}")
    return K


def _check_frame(frame: object, i: int, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate one frame tuple; returns ``(rgb uint8 contiguous, depth float32 with 0 = invalid, T float64)``.

    A 4-tuple's ``mask`` (H, W) bool zeroes the depth where it is True.
    """
    mask = None
    try:
        if isinstance(frame, tuple | list) and len(frame) == 4:
            rgb, depth, T, mask = frame
        else:
            rgb, depth, T = frame  # type: ignore[misc]
    except (TypeError, ValueError):
        raise ValueError(f"frame {i}: expected a (rgb, depth_m, T_world_cam[, mask]) tuple") from None
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.shape != (height, width, 3) or rgb.dtype != np.uint8:
        raise ValueError(f"frame {i}: rgb must be ({height}, {width}, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.shape != (height, width) or not np.issubdtype(depth.dtype, np.number):
        raise ValueError(f"frame {i}: depth_m must be numeric ({height}, {width}), got {depth.shape} {depth.dtype}")
    T = check_pose(f"frame {i}: T_world_cam", T)
    d = depth.astype(np.float32)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != (height, width):
            raise ValueError(f"frame {i}: mask must be ({height}, {width}), got {m.shape}")
        d[m] = 0.0
    return np.ascontiguousarray(rgb), np.ascontiguousarray(d), T


_VBG_DEPTH_SCALE = 5000.0  # uint16 depth units per metre for the VoxelBlockGrid fallback (0.2 mm steps)


@functools.cache
def _scalable_tsdf_works() -> bool:
    """Probe: does the legacy ``ScalableTSDFVolume`` give a mesh for a flat wall at 1 m?

    Some Open3D builds (seen with the open3d 0.20 wheel here) integrate nothing with it and always
    extract an empty mesh; `integrate_tsdf` then uses the tensor ``VoxelBlockGrid`` instead.
    """
    integ = o3d.pipelines.integration
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.full((48, 64, 3), 128, np.uint8)),
        o3d.geometry.Image(np.ones((48, 64), np.float32)),
        depth_scale=1.0,
        depth_trunc=4.0,
        convert_rgb_to_intensity=False,
    )
    volume = integ.ScalableTSDFVolume(voxel_length=0.02, sdf_trunc=0.08, color_type=integ.TSDFVolumeColorType.RGB8)
    volume.integrate(rgbd, o3d.camera.PinholeCameraIntrinsic(64, 48, 50.0, 50.0, 32.0, 24.0), np.eye(4))
    ok = len(volume.extract_triangle_mesh().vertices) > 0
    if not ok:
        logger.warning("open3d %s: ScalableTSDFVolume extracts empty meshes; using VoxelBlockGrid", o3d.__version__)
    return ok


def integrate_tsdf(frames: Iterable[FrameTuple], intrinsics: np.ndarray | tuple[float, ...] | list[float], width: int,
                   height: int, voxel_m: float = 0.01, sdf_trunc_m: float = 0.04, depth_max_m: float = 4.0
                   ) -> o3d.geometry.TriangleMesh:
    """Integrate posed RGB-D frames into a scalable TSDF volume and extract a coloured mesh.

    Uses Open3D's ``ScalableTSDFVolume`` (RGB8 colour) with the extrinsic passed world-to-camera,
    ``T_cam_world = se3_inv(T_world_cam)``. Where this Open3D build's ``ScalableTSDFVolume`` is found
    broken (a one-off probe extracts an empty mesh from a flat wall), the same integration runs on the
    tensor ``VoxelBlockGrid`` (CPU, voxel hashing, same conventions) instead, with a warning.

    Args:
        frames: ``(rgb, depth_m, T_world_cam)`` tuples (see the module docstring); consumed once.
        intrinsics: (4,) ``[fx, fy, cx, cy]``, pixels.
        width: image width, pixels.
        height: image height, pixels.
        voxel_m: TSDF voxel size, metres.
        sdf_trunc_m: TSDF truncation distance, metres (typically 3-5 voxels).
        depth_max_m: readings farther than this are ignored, metres.

    Returns:
        Mesh in the world frame (metres) with per-vertex RGB colours in [0, 1] and vertex normals; empty
        when no frame was given.

    Raises:
        ValueError: bad intrinsics, sizes, parameters or frame shapes/poses.
    """
    K = _check_common(intrinsics, width, height, voxel_m)
    if not np.isfinite(sdf_trunc_m) or sdf_trunc_m <= 0:
        raise ValueError(f"sdf_trunc_m must be > 0, got {sdf_trunc_m}")
    if not np.isfinite(depth_max_m) or depth_max_m <= 0:
        raise ValueError(f"depth_max_m must be > 0, got {depth_max_m}")
    width, height = int(width), int(height)
    if _scalable_tsdf_works():
        mesh, n = _integrate_scalable(frames, K, width, height, voxel_m, sdf_trunc_m, depth_max_m)
    else:
        mesh, n = _integrate_voxel_block_grid(frames, K, width, height, voxel_m, sdf_trunc_m, depth_max_m)
    mesh.compute_vertex_normals()
    logger.info(
        "TSDF: integrated %d frames (voxel %.3f m): %d vertices, %d triangles",
        n,
        voxel_m,
        len(mesh.vertices),
        len(mesh.triangles),
    )
    return mesh


def _integrate_scalable(frames: Iterable[FrameTuple], K: np.ndarray, width: int, height: int, voxel_m: float,
                        sdf_trunc_m: float, depth_max_m: float) -> tuple[o3d.geometry.TriangleMesh, int]:
    """Legacy ``ScalableTSDFVolume`` integration; returns ``(mesh, number of frames)``."""
    intrinsic = o3d.camera.PinholeCameraIntrinsic(width, height, K[0], K[1], K[2], K[3])
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=float(voxel_m),
        sdf_trunc=float(sdf_trunc_m),
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
    )
    n = 0
    for i, frame in enumerate(frames):
        rgb, depth, T_world_cam = _check_frame(frame, i, width, height)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(rgb),
            o3d.geometry.Image(depth),
            depth_scale=1.0,
            depth_trunc=float(depth_max_m),
            convert_rgb_to_intensity=False,
        )
        # Open3D's extrinsic is world-to-camera.
        T_cam_world = se3_inv(T_world_cam)
        volume.integrate(rgbd, intrinsic, T_cam_world)
        n += 1
    return volume.extract_triangle_mesh(), n


def _integrate_voxel_block_grid(frames: Iterable[FrameTuple], K: np.ndarray, width: int, height: int, voxel_m: float,
                                sdf_trunc_m: float, depth_max_m: float) -> tuple[o3d.geometry.TriangleMesh, int]:
    """Tensor ``VoxelBlockGrid`` integration (CPU), same conventions; returns ``(legacy mesh, frames)``."""
    o3c = o3d.core
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=float(voxel_m),
        block_resolution=8,
        block_count=20000,  # initial capacity; the CPU hash map grows as needed
        device=device,
    )
    intrinsic = o3c.Tensor(np.array([[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]]), o3c.float64)
    trunc_mult = float(sdf_trunc_m / voxel_m)
    n = 0
    for i, frame in enumerate(frames):
        rgb, depth, T_world_cam = _check_frame(frame, i, width, height)
        depth_u16 = np.clip(np.rint(depth * _VBG_DEPTH_SCALE), 0, 65535).astype(np.uint16)
        depth_t = o3d.t.geometry.Image(o3c.Tensor(depth_u16))
        colour_t = o3d.t.geometry.Image(o3c.Tensor(rgb))
        # Open3D's extrinsic is world-to-camera.
        T_cam_world = o3c.Tensor(se3_inv(T_world_cam), o3c.float64)
        if np.any(depth_u16):
            blocks = vbg.compute_unique_block_coordinates(
                depth_t, intrinsic, T_cam_world, _VBG_DEPTH_SCALE, float(depth_max_m), trunc_voxel_multiplier=trunc_mult
            )
            vbg.integrate(
                blocks,
                depth_t,
                colour_t,
                intrinsic,
                intrinsic,
                T_cam_world,
                _VBG_DEPTH_SCALE,
                float(depth_max_m),
                trunc_voxel_multiplier=trunc_mult,
            )
        n += 1
    if n == 0:
        return o3d.geometry.TriangleMesh(), 0
    try:
        mesh = vbg.extract_triangle_mesh(weight_threshold=0.0).to_legacy()
    except RuntimeError:  # nothing integrated (no valid depth anywhere)
        mesh = o3d.geometry.TriangleMesh()
    return mesh, n


def point_cloud(frames: Iterable[FrameTuple], intrinsics: np.ndarray | tuple[float, ...] | list[float], width: int,
                height: int, voxel_m: float = 0.01, stride: int = 4, depth_max_m: float = 4.0) -> o3d.geometry.PointCloud:
    """Back-project posed RGB-D frames into one coloured world point cloud (the fast map option).

    Args:
        frames: ``(rgb, depth_m, T_world_cam)`` tuples (see the module docstring); consumed once.
        intrinsics: (4,) ``[fx, fy, cx, cy]``, pixels.
        width: image width, pixels.
        height: image height, pixels.
        voxel_m: voxel size of the final downsampling, metres.
        stride: use every ``stride``-th pixel along each image axis.
        depth_max_m: readings farther than this are ignored, metres.

    Returns:
        Point cloud in the world frame (metres) with RGB colours in [0, 1]; empty when there are no
        valid readings.

    Raises:
        ValueError: bad intrinsics, sizes, parameters or frame shapes/poses.
    """
    K = _check_common(intrinsics, width, height, voxel_m)
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride}")
    if not np.isfinite(depth_max_m) or depth_max_m <= 0:
        raise ValueError(f"depth_max_m must be > 0, got {depth_max_m}")
    width, height, stride = int(width), int(height), int(stride)
    fx, fy, cx, cy = K
    vv, uu = np.mgrid[0:height:stride, 0:width:stride]
    rx = (uu.astype(np.float64) - cx) / fx
    ry = (vv.astype(np.float64) - cy) / fy
    points: list[np.ndarray] = []
    colours: list[np.ndarray] = []
    n = 0
    for i, frame in enumerate(frames):
        rgb, depth, T_world_cam = _check_frame(frame, i, width, height)
        z = depth[::stride, ::stride].astype(np.float64)
        ok = (z > 0) & (z <= depth_max_m)
        zc = z[ok]
        p_cam = np.stack([rx[ok] * zc, ry[ok] * zc, zc], axis=1)  # (N, 3) camera frame
        points.append(p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3])  # p_world = T_world_cam @ p_cam
        colours.append(rgb[::stride, ::stride][ok].astype(np.float64) / 255.0)
        n += 1
    pcd = o3d.geometry.PointCloud()
    if points:
        pcd.points = o3d.utility.Vector3dVector(np.concatenate(points))
        pcd.colors = o3d.utility.Vector3dVector(np.concatenate(colours))
        pcd = pcd.voxel_down_sample(float(voxel_m))
    logger.info("point cloud: %d frames, %d points after %.3f m voxel downsampling", n, len(pcd.points), voxel_m)
    return pcd


def write_map(path: str | os.PathLike[str], geometry: o3d.geometry.TriangleMesh | o3d.geometry.PointCloud) -> Path:
    """Write a mesh or point cloud to a ``.ply`` file atomically (temporary name, then rename).

    Args:
        path: output file; must end in ``.ply``; its parent folder is created if needed.
        geometry: an Open3D ``TriangleMesh`` or ``PointCloud``.

    Returns:
        ``path`` as a `Path`.

    Raises:
        ValueError: ``path`` does not end in ``.ply`` or ``geometry`` is of another type.
        CemslamError: the file cannot be written.
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"{path}: map files are written as .ply")
    if isinstance(geometry, o3d.geometry.TriangleMesh):
        empty = len(geometry.vertices) == 0

        def writer(p: str) -> bool:
            return bool(o3d.io.write_triangle_mesh(p, geometry, write_ascii=False))

    elif isinstance(geometry, o3d.geometry.PointCloud):
        empty = len(geometry.points) == 0

        def writer(p: str) -> bool:
            return bool(o3d.io.write_point_cloud(p, geometry, write_ascii=False))

    else:
        raise ValueError(f"geometry must be an open3d TriangleMesh or PointCloud, got {type(geometry).__name__}")
    if empty:
        raise CemslamError(f"{path}: the map is empty (no vertices/points); nothing to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.tmp-", suffix=".ply", dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise CemslamError(f"{path}: cannot create the output folder or a temporary file: {e}") from e
    try:
        if not writer(tmp_name) or os.path.getsize(tmp_name) == 0:
            raise CemslamError(f"{path}: Open3D failed to write the map")
        os.replace(tmp_name, path)
    except OSError as e:
        raise CemslamError(f"{path}: cannot write the map: {e}") from e
    finally:
        if os.path.exists(tmp_name):
            os.remove(tmp_name)
    logger.info("wrote map %s", path)
    return path
