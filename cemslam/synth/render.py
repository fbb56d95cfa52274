"""`Renderer`: Open3D tensor raycasting of the scene, Lambertian shading and depth of one camera pose.

Open3D is imported on first use, so importing `cemslam.synth` does not load it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from cemslam.errors import SynthError
from cemslam.geometry.lie import se3_inv
from cemslam.synth.config import DEPTH_SCALE, SynthConfig
from cemslam.synth.scene import SceneObject
from cemslam.synth.texture import SolidTexture

if TYPE_CHECKING:
    import open3d as o3d

_LIGHTS = (
    (np.array([0.45, -0.35, 0.82]), 0.55),
    (np.array([-0.6, 0.7, 0.38]), 0.25),
)
_AMBIENT = 0.35


class Renderer:
    """Raycasts the scene for one camera pose at a time."""

    def __init__(self, config: SynthConfig, objects: list[SceneObject], texture: SolidTexture) -> None:
        self.config = config
        self.objects = objects
        self.texture = texture
        fx, fy, cx, cy = config.intrinsics()
        w, h = int(config.width), int(config.height)
        ss = int(config.supersample)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        # Pixel-centre rays (depth), then sub-pixel rays (colour) when supersampling.
        self.rays_centre = (
            np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3).astype(np.float32)
        )
        if ss == 1:
            self.rays_colour = self.rays_centre
        else:
            offs = (np.arange(ss) + 0.5) / ss - 0.5
            sub = [
                np.stack([(u + du - cx) / fx, (v + dv - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
                for dv in offs
                for du in offs
            ]
            self.rays_colour = np.concatenate(sub, axis=0).astype(np.float32)
        self.pixel_angle = 1.0 / np.sqrt(fx * fy)  # footprint per metre of z, metres
        mats = [o.material for o in objects]
        self.base = np.array([m.base for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.alt = np.array([m.alt for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.sdir = np.array([m.stripe_dir for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.sper = np.array([m.stripe_period for m in mats] + [0.0], dtype=np.float32)
        self.sduty = np.array([m.stripe_duty for m in mats] + [0.0], dtype=np.float32)
        self.chk = np.array([m.checker_m for m in mats] + [0.0], dtype=np.float32)
        self.offset = np.array([m.offset for m in mats] + [np.zeros(3)], dtype=np.float32)
        self.sphere_centre = np.array(
            [o.T_world_obj[:3, 3] if o.kind == "sphere" else np.zeros(3) for o in objects] + [np.zeros(3)],
            dtype=np.float32,
        )
        self.is_sphere = np.array([o.kind == "sphere" for o in objects] + [False])
        self.moving_ids = np.array([i for i, o in enumerate(objects) if o.moving], dtype=np.int64)
        import open3d as o3d  # here, in the calling thread, before any worker thread needs it

        self.static_scene: o3d.t.geometry.RaycastingScene | None = None
        if self.moving_ids.size == 0:
            self.static_scene = self._make_scene(0.0)
            # The first query builds the BVH; do it here so worker threads only ever read the scene.
            self.static_scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 1, 1, 0, 0]], dtype=np.float32)))

    def _make_scene(self, t_s: float) -> o3d.t.geometry.RaycastingScene:
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        for i, obj in enumerate(self.objects):
            T = obj.pose_at(t_s)
            verts = obj.mesh_vertices @ T[:3, :3].T + T[:3, 3]
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(verts.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(obj.mesh_triangles.astype(np.int32))
            gid = scene.add_triangles(mesh)
            if gid != i:
                raise SynthError(f"unexpected Open3D geometry id {gid} for object {i}")
        return scene

    def render(
        self, T_world_cam: np.ndarray, t_s: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
        """Render one frame.

        Args:
            T_world_cam: (4, 4) camera pose.
            t_s: time since the first frame, seconds (poses of moving objects).
            rng: generator for depth noise.

        Returns:
            ``(bgr, depth_u16, mask_u8, poses)``: (H, W, 3) uint8 BGR, (H, W) uint16 depth
            (``z * 5000``), (H, W) uint8 moving-object ids (1-based, 0 = static), and the moving objects'
            ``T_world_obj`` (4, 4) at this time.
        """
        cfg = self.config
        h, w = int(cfg.height), int(cfg.width)
        scene = self.static_scene if self.static_scene is not None else self._make_scene(t_s)
        poses = [self.objects[i].pose_at(t_s) for i in self.moving_ids]
        T_obj_world = {int(i): se3_inv(p) for i, p in zip(self.moving_ids, poses, strict=True)}
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]

        z, gid_c, nrm, dirs = self._cast(scene, self.rays_centre, R, c)
        z_col, gid = z, gid_c
        if self.rays_colour is not self.rays_centre:
            z_col, gid, nrm, dirs = self._cast(scene, self.rays_colour, R, c)
        colour = self._colour(z_col, gid, nrm, dirs, c, T_obj_world)
        ss2 = int(cfg.supersample) ** 2
        if ss2 > 1:
            colour = colour.reshape(ss2, h * w, 3).mean(axis=0)
        bgr = np.clip(np.rint(colour[:, ::-1] * 255.0), 0, 255).astype(np.uint8).reshape(h, w, 3)

        z = z.astype(np.float64)
        valid = np.isfinite(z) & (z <= cfg.depth_max_m) & (z > 0)
        z_out = np.where(valid, z, 0.0)
        if cfg.depth_noise_m > 0:
            z_out = z_out + rng.normal(size=z_out.shape) * (cfg.depth_noise_m * z_out**2)
            valid &= (z_out > 0) & (z_out <= 65535 / DEPTH_SCALE)
        depth = np.where(valid, np.rint(z_out * DEPTH_SCALE), 0).astype(np.uint16).reshape(h, w)
        mask = np.zeros(h * w, dtype=np.uint8)
        for k, i in enumerate(self.moving_ids):
            mask[gid_c == i] = k + 1
        return bgr, depth, mask.reshape(h, w), poses

    def _cast(
        self, scene: o3d.t.geometry.RaycastingScene, rays_cam: np.ndarray, R: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        import open3d as o3d

        # float32 matmul with a contiguous operand (float64 BLAS here can stall behind Open3D's threads).
        dirs = rays_cam @ np.ascontiguousarray(R.T, dtype=np.float32)
        rays = np.empty((rays_cam.shape[0], 6), dtype=np.float32)
        rays[:, :3] = c
        rays[:, 3:] = dirs
        out = scene.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy()  # float32, parametric: hit = c + t * dirs, so t is the z-depth
        gid = out["geometry_ids"].numpy().astype(np.int64)
        gid[~np.isfinite(t)] = len(self.objects)
        nrm = out["primitive_normals"].numpy()
        return t, gid, nrm, rays[:, 3:]

    def _colour(
        self,
        z: np.ndarray,
        gid: np.ndarray,
        nrm: np.ndarray,
        dirs: np.ndarray,
        c: np.ndarray,
        T_obj_world: dict[int, np.ndarray],
    ) -> np.ndarray:
        """Shaded RGB (N, 3) in [0, 1] for rays with z-depth ``z`` (N,) hitting geometry ``gid`` (N,)."""
        f32 = np.float32
        hit = np.isfinite(z)
        zh = np.where(hit, z, f32(1.0))
        p = c.astype(f32) + dirs * zh[:, None]  # world hit points, metres
        is_sph = self.is_sphere[gid]
        nrm = nrm.copy()
        if np.any(is_sph):
            ns = p[is_sph] - self.sphere_centre[gid[is_sph]]
            nrm[is_sph] = ns / np.linalg.norm(ns, axis=1, keepdims=True)
        dlen = np.sqrt(np.einsum("ij,ij->i", dirs, dirs))
        cos_view = np.einsum("ij,ij->i", nrm, dirs) / dlen
        nrm *= -np.sign(cos_view + f32(1e-12))[:, None]  # face the camera
        # Texture-space points: world for static geometry, object frame for moving objects.
        tex_p = p.copy()
        for i, Tow in T_obj_world.items():
            sel = gid == i
            if np.any(sel):
                tex_p[sel] = p[sel] @ Tow[:3, :3].T.astype(f32) + Tow[:3, 3].astype(f32)
        tex_p += self.offset[gid]
        # Footprint: pixel size at this depth, stretched by the obliquity of the surface.
        footprint = zh * dlen * f32(self.pixel_angle) / np.clip(np.abs(cos_view), f32(0.25), f32(1.0))
        albedo = self.texture.shade(
            tex_p,
            footprint,
            self.base[gid],
            self.alt[gid],
            self.sdir[gid],
            self.sper[gid],
            self.sduty[gid],
            self.chk[gid],
        )
        light = np.full(len(z), _AMBIENT, dtype=f32)
        for d, strength in _LIGHTS:
            dn = (d / np.linalg.norm(d)).astype(f32)
            light += f32(strength) * np.clip(nrm @ dn, f32(0.0), None)
        rgb = albedo * light[:, None]
        rgb[~hit] = 0.0
        return rgb
