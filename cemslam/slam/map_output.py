"""The fused map of a run: its frames with their optimized poses, as a mesh or a point cloud (.ply)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from cemslam.config import Config
from cemslam.geometry.trajectory import Trajectory
from cemslam.io.tum import TumSequence
from cemslam.slam.depth import DepthFn, frame_depth, static_depth


def write_fused_map(seq: TumSequence, optimized: Trajectory, config: Config, path: Path,
                    depth_fn: DepthFn | None = None,
                    frame_ids: Sequence[int] | None = None,
                    dynamic_mask: Callable[[int], np.ndarray | None] | None = None) -> Path:
    """Fuse every ``map.frame_stride``-th frame with its optimized pose into a mesh or point cloud (.ply).

    ``depth_fn`` (RGB (H, W, 3) uint8 -> (H, W) metres) gives the depth of frames read without depth.
    ``frame_ids``: sequence position of each pose of ``optimized`` (default: 0, 1, ...; differs when bad
    frames were skipped). ``dynamic_mask`` (pose index -> (h, w) bool at any resolution, or None) marks
    moving pixels that are left out (resized to the frame size, nearest).
    """
    import cv2

    from cemslam.backend.mapping import integrate_tsdf, point_cloud, write_map

    mc = config.map
    K = seq.intrinsics

    def frames() -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for k in range(0, len(optimized), mc.frame_stride):
            f = seq.frame(frame_ids[k] if frame_ids is not None else k)
            depth = frame_depth(f, depth_fn)
            m = dynamic_mask(k) if dynamic_mask is not None else None
            if m is not None:
                depth = static_depth(depth, cv2.resize(m.astype(np.uint8), (depth.shape[1], depth.shape[0]),
                                                       interpolation=cv2.INTER_NEAREST) > 0)
            yield f.rgb, depth, optimized.T_world_cam[k]

    if mc.kind == "mesh":
        geometry = integrate_tsdf(frames(), K.as_array(), K.width, K.height, voxel_m=mc.voxel_m,
                                  sdf_trunc_m=4 * mc.voxel_m, depth_max_m=mc.depth_max_m)
    else:
        geometry = point_cloud(frames(), K.as_array(), K.width, K.height, voxel_m=mc.voxel_m,
                               depth_max_m=mc.depth_max_m)
    return write_map(path, geometry)
