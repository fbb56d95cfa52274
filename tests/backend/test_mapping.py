"""Tests of `cemslam.backend.mapping`: TSDF mesh and point cloud from synthetic frames, .ply round trip, inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from cemslam.backend.mapping import integrate_tsdf, point_cloud, write_map
from cemslam.errors import CemslamError
from cemslam.geometry.trajectory import read_tum
from cemslam.io.tum import TumSequence
from cemslam.synth import ROOM_MAX, ROOM_MIN, SynthConfig, generate_sequence

VOXEL_M = 0.03  # coarse, to keep the test fast


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = generate_sequence(tmp_path_factory.mktemp("mapping") / "seq", SynthConfig(width=160, height=120, n_frames=6))
    seq = TumSequence(root)
    gt = read_tum(Path(root) / "groundtruth.txt")
    frames = [(f.rgb, f.depth_m, gt.T_world_cam[f.index]) for f in seq]
    K = seq.intrinsics.as_array()
    # Ground-truth surface points, back-projected here independently of the module: p_world = T_world_cam @ p_cam.
    pts = []
    vv, uu = np.mgrid[0:120, 0:160]
    for _, depth, T in frames:
        ok = depth > 0
        z = depth[ok].astype(np.float64)
        p = np.stack([(uu[ok] - K[2]) / K[0] * z, (vv[ok] - K[3]) / K[1] * z, z], axis=1)
        pts.append(p @ T[:3, :3].T + T[:3, 3])
    truth = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    return {"frames": frames, "K": K, "truth": truth}


def _check_in_room_and_on_surfaces(xyz: np.ndarray, truth: o3d.geometry.PointCloud, tol_m: float) -> None:
    assert np.all(xyz >= ROOM_MIN - tol_m) and np.all(xyz <= ROOM_MAX + tol_m)
    dist = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).compute_point_cloud_distance(truth))
    assert np.median(dist) < 0.5 * VOXEL_M and np.percentile(dist, 95) < tol_m


def test_tsdf_mesh_round_trip(scene: dict, tmp_path: Path) -> None:
    mesh = integrate_tsdf(iter(scene["frames"]), scene["K"], 160, 120, voxel_m=VOXEL_M, sdf_trunc_m=4 * VOXEL_M)
    assert len(mesh.vertices) > 100 and len(mesh.triangles) > 100
    out = write_map(tmp_path / "maps" / "mesh.ply", mesh)
    assert out.is_file() and [p.name for p in out.parent.iterdir()] == ["mesh.ply"]  # no temp file left
    back = o3d.io.read_triangle_mesh(str(out))
    assert len(back.vertices) == len(mesh.vertices) and len(back.triangles) == len(mesh.triangles)
    assert back.has_vertex_colors()
    _check_in_room_and_on_surfaces(np.asarray(back.vertices), scene["truth"], 2 * VOXEL_M)


def test_point_cloud_round_trip(scene: dict, tmp_path: Path) -> None:
    pcd = point_cloud(scene["frames"], scene["K"], 160, 120, voxel_m=VOXEL_M, stride=4)
    assert len(pcd.points) > 100 and pcd.has_colors()
    out = write_map(tmp_path / "cloud.ply", pcd)
    back = o3d.io.read_point_cloud(str(out))
    assert len(back.points) == len(pcd.points) and back.has_colors()
    colours = np.asarray(back.colors)
    assert colours.min() >= 0.0 and colours.max() <= 1.0
    _check_in_room_and_on_surfaces(np.asarray(back.points), scene["truth"], VOXEL_M)


def test_write_map_errors(tmp_path: Path) -> None:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.zeros((3, 3))))
    with pytest.raises(ValueError):
        write_map(tmp_path / "cloud.pcd", pcd)
    with pytest.raises(ValueError):
        write_map(tmp_path / "x.ply", np.zeros((3, 3)))  # type: ignore[arg-type]
    with pytest.raises(CemslamError):
        write_map(tmp_path / "empty.ply", o3d.geometry.TriangleMesh())
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(CemslamError):
        write_map(tmp_path / "file" / "cloud.ply", pcd)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_bad_inputs_raise(scene: dict) -> None:
    rgb, depth, T = scene["frames"][0]
    K = scene["K"]
    bad_frames = [
        [(rgb[:, :, 0], depth, T)],  # rgb not (H, W, 3)
        [(rgb.astype(np.float32), depth, T)],  # rgb not uint8
        [(rgb, depth[:-1], T)],  # depth shape
        [(rgb, depth, T[:3])],  # pose shape
        [(rgb, depth, np.full((4, 4), np.nan))],  # pose not finite
        [(rgb, depth)],  # not a triple
    ]
    for fn in (integrate_tsdf, point_cloud):
        for frames in bad_frames:
            with pytest.raises(ValueError):
                fn(frames, K, 160, 120)
        with pytest.raises(ValueError):
            fn([], K[:3], 160, 120)
        with pytest.raises(ValueError):
            fn([], K, 0, 120)
        with pytest.raises(ValueError):
            fn([], K, 160, 120, voxel_m=0.0)
    with pytest.raises(ValueError):
        point_cloud([], K, 160, 120, stride=0)
    with pytest.raises(ValueError):
        integrate_tsdf([], K, 160, 120, sdf_trunc_m=-1.0)
    assert len(point_cloud([], K, 160, 120).points) == 0
