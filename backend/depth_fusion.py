"""Keyframe depth fusion: warp neighbour depth maps into a keyframe and fuse them per pixel.

Each depth reading ``z`` (metres) is modelled as Gaussian with std ``sigma_coeff * z**2`` (the
Kinect-like quadratic model of `cemslam.synth`). A neighbour's depth map is forward-warped into the
keyframe with the relative pose ``T_kf_nb`` (``p_kf = T_kf_nb @ p_nb``, see `cemslam.geometry.lie`), z-buffered
(nearest surface wins), and fused into the keyframe's estimate by inverse-variance weighting. A warped
reading is fused only if it agrees with the current estimate within ``consistency_sigmas`` stds of the
innovation (otherwise it is an occlusion, a dis-occlusion or an outlier). Pixels the keyframe did not
measure (holes) are filled from the neighbours only where at least ``min_support`` of them agree.

Frames: camera x right, y down, z forward; pixel ``(u, v)`` (column, row, integer centres) looks along
``[(u - cx) / fx, (v - cy) / fy, 1]``; depth is z-depth, 0 = no reading.

Example:
    >>> fuser = KeyframeDepthFuser(depth_kf, (fx, fy, cx, cy))  # doctest: +SKIP
    >>> for depth_nb, T_kf_nb in neighbours:  # doctest: +SKIP
    ...     fuser.add(depth_nb, T_kf_nb)
    >>> depth_fused, std_fused = fuser.fused()  # doctest: +SKIP
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated

import numpy as np

from cemslam import validation
from cemslam.geometry.lie import check_pose
from cemslam.validation import Range

logger = logging.getLogger(__name__)

_MIN_Z_M = 1e-3  # warped points closer than this to the keyframe's image plane are dropped, metres


@dataclass
class DepthFusionConfig:
    """Parameters of `KeyframeDepthFuser`.

    Attributes:
        enabled: fuse neighbours at all; when False, `KeyframeDepthFuser.add` is a no-op and
            `KeyframeDepthFuser.fused` returns the keyframe's own depth and model std.
        max_neighbours: most neighbours fused into one keyframe; further `add` calls are ignored.
        sigma_coeff: sensor noise model, std = ``sigma_coeff * z**2`` metres (z in metres), i.e. the
            std at 1 m. 0.0015 is Kinect-like (1.5 mm at 1 m, 6 mm at 2 m).
        min_sigma_m: floor on every reading's std, metres (default: TUM depth quantisation, 1/5000 m).
        consistency_sigmas: a warped reading is fused only when ``|z - mu| <= k * sqrt(var_mu + var_z)``
            (``mu`` the current fused estimate, ``k`` this value); otherwise it is an occlusion/outlier.
        fill_holes: fill keyframe pixels without a reading from consistent neighbour readings.
        min_support: a hole pixel is filled only when at least this many neighbours observed it
            consistently (consistent = within ``consistency_sigmas`` of their median).
        min_inlier_fraction: a whole neighbour is rejected (wrong pose) when fewer than this fraction of
            its warped readings that land on measured keyframe pixels pass the consistency check;
            0 disables the check.
    """

    enabled: bool = True
    max_neighbours: Annotated[int, Range(ge=0)] = 6
    sigma_coeff: Annotated[float, Range(gt=0, finite=True)] = 0.0015
    min_sigma_m: Annotated[float, Range(gt=0, finite=True)] = 0.0002
    consistency_sigmas: Annotated[float, Range(gt=0, finite=True)] = 3.0
    fill_holes: bool = True
    min_support: Annotated[int, Range(ge=1)] = 2
    min_inlier_fraction: Annotated[float, Range(ge=0, le=1)] = 0.5

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check every field (again: a config may be changed after it was made).

        Raises:
            ValueError: a field is out of range.
        """
        validation.validate(self)


def _check_intrinsics(intrinsics: np.ndarray | tuple[float, ...] | list[float]) -> np.ndarray:
    K = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
    if K.shape != (4,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[1] <= 0:
        raise ValueError(f"intrinsics must be (4,) finite [fx, fy, cx, cy] with fx, fy > 0, got {intrinsics!r}")
    return K


class KeyframeDepthFuser:
    """Fuse neighbour depth maps into one keyframe's depth map.

    Warping rounds each projected neighbour reading to the *nearest* keyframe pixel rather than
    splatting it bilinearly: a bilinear splat spreads one reading over 4 pixels, so at depth
    discontinuities it blends foreground and background into the same pixel (flying pixels) and the
    nearest-wins z-buffer no longer has one reading per pixel to test. With rounding every fused value is
    a real measurement of one surface point. The price is a sub-pixel offset (at most half a pixel) from
    the pixel centre, i.e. a depth error of ``<= 0.5 px * z / f * tan(incidence)`` on slanted surfaces;
    it differs between neighbours (different sub-pixel offsets) and averages down like noise.

    Args:
        keyframe_depth_m: (H, W) keyframe z-depth, metres; 0 or non-finite = no reading.
        intrinsics: (4,) ``[fx, fy, cx, cy]``, pixels, shared by keyframe and neighbours.
        config: `DepthFusionConfig`; defaults when None.
        mask: optional (H, W) bool, True on keyframe pixels to leave out (e.g. moving objects): their
            readings are dropped, and neighbour readings that land there are not fused either.

    Raises:
        ValueError: bad shapes, non-finite/non-positive focal lengths or an invalid config.

    Attributes:
        n_added: neighbours fused so far.
        n_rejected: neighbours rejected by the whole-frame consistency check.
    """

    def __init__(
        self,
        keyframe_depth_m: np.ndarray,
        intrinsics: np.ndarray | tuple[float, ...] | list[float],
        config: DepthFusionConfig | None = None,
        mask: np.ndarray | None = None,
    ) -> None:
        depth = np.asarray(keyframe_depth_m)
        if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1 or not np.issubdtype(depth.dtype, np.number):
            raise ValueError(f"keyframe_depth_m must be a numeric (H, W) array, got shape {depth.shape}")
        self._mask: np.ndarray | None = None
        if mask is not None:
            m = np.asarray(mask, dtype=bool)
            if m.shape != depth.shape:
                raise ValueError(f"mask must be {depth.shape}, got {m.shape}")
            self._mask = m
            depth = np.where(m, 0.0, depth)
        self.config = config if config is not None else DepthFusionConfig()
        if not isinstance(self.config, DepthFusionConfig):
            raise ValueError(f"config must be a DepthFusionConfig, got {type(self.config).__name__}")
        self.config.validate()
        self._K = _check_intrinsics(intrinsics)
        self._h, self._w = int(depth.shape[0]), int(depth.shape[1])
        fx, fy, cx, cy = self._K
        # Neighbour pixel rays (x/z, y/z), flattened row-major.
        u = np.arange(self._w, dtype=np.float64)
        v = np.arange(self._h, dtype=np.float64)
        self._rx = np.broadcast_to((u - cx) / fx, (self._h, self._w)).ravel().astype(np.float32)
        self._ry = np.broadcast_to(((v - cy) / fy)[:, None], (self._h, self._w)).ravel().astype(np.float32)

        flat = depth.astype(np.float64).ravel()
        valid = np.isfinite(flat) & (flat > 0)
        self._valid0 = valid
        self._mu = np.where(valid, flat, 0.0)
        self._wsum = np.zeros_like(self._mu)
        self._wsum[valid] = 1.0 / self._var_model(self._mu[valid], 1.0)
        self._support = valid.astype(np.int32)
        self._hole_idx = np.flatnonzero(~valid)
        self._hole_pos = np.full(flat.size, -1, dtype=np.int64)
        self._hole_pos[self._hole_idx] = np.arange(self._hole_idx.size)
        self._hole_z: list[np.ndarray] = []  # per neighbour (M,) float32, NaN = not observed
        self._hole_var: list[np.ndarray] = []
        self.n_added = 0
        self.n_rejected = 0

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the keyframe."""
        return self._h, self._w

    def _var_model(self, z: np.ndarray, dz_dznb: np.ndarray | float) -> np.ndarray:
        """Variance (metres^2) of a reading of depth ``z`` scaled by the Jacobian to the keyframe's z."""
        sigma = np.maximum(self.config.sigma_coeff * z**2 * np.abs(dz_dznb), self.config.min_sigma_m)
        return sigma**2

    def add(self, neighbour_depth_m: np.ndarray, T_kf_nb: np.ndarray, mask: np.ndarray | None = None) -> bool:
        """Warp a neighbour's depth map into the keyframe and fuse it.

        Args:
            neighbour_depth_m: (H, W) neighbour z-depth, metres; 0 or non-finite = no reading.
            mask: optional (H, W) bool, True on neighbour pixels to leave out (e.g. moving objects).
            T_kf_nb: (4, 4) pose of the neighbour in the keyframe (maps neighbour-camera points to
                keyframe-camera points, ``p_kf = T_kf_nb @ p_nb``), metres.

        Returns:
            True when the neighbour was fused; False when fusion is disabled, ``max_neighbours`` were
            already fused, or the neighbour failed the whole-frame consistency check (wrong pose).

        Raises:
            ValueError: wrong depth shape or a non-finite / non-homogeneous pose.
        """
        d = np.asarray(neighbour_depth_m)
        if d.shape != (self._h, self._w) or not np.issubdtype(d.dtype, np.number):
            raise ValueError(f"neighbour_depth_m must be numeric with shape {(self._h, self._w)}, got {d.shape}")
        if mask is not None:
            if np.shape(mask) != d.shape:
                raise ValueError(f"mask must be {d.shape}, got {np.shape(mask)}")
            d = np.where(np.asarray(mask, dtype=bool), 0.0, d)
        T = check_pose("T_kf_nb", T_kf_nb)
        cfg = self.config
        if not cfg.enabled:
            return False
        if self.n_added >= cfg.max_neighbours:
            logger.debug("max_neighbours=%d reached; neighbour ignored", cfg.max_neighbours)
            return False

        # The warp runs in float32 (half the memory traffic; 1e-7 relative error is far below the noise).
        flat = d.ravel()
        sel = np.flatnonzero(np.isfinite(flat) & (flat > 0))
        z_nb = flat[sel].astype(np.float32)
        rx, ry = self._rx[sel], self._ry[sel]
        R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
        # p_kf = R @ (ray * z_nb) + t, with ray = (rx, ry, 1); a = R @ ray.
        a2 = R[2, 0] * rx + R[2, 1] * ry + R[2, 2]
        z = a2 * z_nb + t[2]
        front = z > _MIN_Z_M
        fx, fy, cx, cy = (np.float32(k) for k in self._K)
        inv_z = np.float32(1.0) / np.where(front, z, np.float32(1.0))
        u = np.rint(fx * ((R[0, 0] * rx + R[0, 1] * ry + R[0, 2]) * z_nb + t[0]) * inv_z + cx)
        v = np.rint(fy * ((R[1, 0] * rx + R[1, 1] * ry + R[1, 2]) * z_nb + t[1]) * inv_z + cy)
        keep = np.flatnonzero(front & (u >= 0) & (u < self._w) & (v >= 0) & (v < self._h))
        lin = v[keep].astype(np.int64) * self._w + u[keep].astype(np.int64)
        z, z_nb, a2 = z[keep], z_nb[keep], a2[keep]

        # Z-buffer: the nearest warped reading per keyframe pixel wins.
        zbuf = np.full(self._h * self._w, np.inf, dtype=np.float32)
        np.minimum.at(zbuf, lin, z)
        win = np.flatnonzero(z == zbuf[lin])
        # Exact depth ties: keep one reading per pixel (O(n) ownership trick instead of a sort).
        owner = np.full(self._h * self._w, -1, dtype=np.int64)
        owner[lin[win]] = win
        win = win[owner[lin[win]] == win]
        lin, z = lin[win], z[win].astype(np.float64)
        var = self._var_model(z_nb[win].astype(np.float64), a2[win])  # reading's noise along its ray, on kf z

        on_valid = self._valid0[lin]
        lv, zv, varv = lin[on_valid], z[on_valid], var[on_valid]
        mu0, w0 = self._mu[lv], self._wsum[lv]
        ok = np.abs(zv - mu0) <= cfg.consistency_sigmas * np.sqrt(1.0 / w0 + varv)
        n_overlap = int(lv.size)
        inlier_fraction = float(ok.mean()) if n_overlap else 1.0
        if n_overlap and inlier_fraction < cfg.min_inlier_fraction:
            self.n_rejected += 1
            logger.warning(
                "neighbour rejected: only %.1f%% of %d overlapping readings are consistent (min %.1f%%); wrong pose?",
                100.0 * inlier_fraction,
                n_overlap,
                100.0 * cfg.min_inlier_fraction,
            )
            return False

        lo, wo = lv[ok], 1.0 / varv[ok]
        self._mu[lo] = (w0[ok] * mu0[ok] + wo * zv[ok]) / (w0[ok] + wo)
        self._wsum[lo] += wo
        self._support[lo] += 1

        if cfg.fill_holes and self._hole_idx.size:
            hole = ~on_valid
            pos = self._hole_pos[lin[hole]]
            hz = np.full(self._hole_idx.size, np.nan, dtype=np.float32)
            hv = np.full(self._hole_idx.size, np.nan, dtype=np.float32)
            hz[pos] = z[hole]
            hv[pos] = var[hole]
            self._hole_z.append(hz)
            self._hole_var.append(hv)
        self.n_added += 1
        logger.debug(
            "neighbour %d fused: %d of %d overlapping readings consistent (%.1f%%)",
            self.n_added,
            int(ok.sum()),
            n_overlap,
            100.0 * inlier_fraction,
        )
        return True

    def _filled_holes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Consensus of the neighbours' hole readings: flat indices, depth, var and support count, each (F,)."""
        empty = (np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64))
        cfg = self.config
        if not (cfg.enabled and cfg.fill_holes) or len(self._hole_z) < cfg.min_support:
            return empty
        Z = np.stack(self._hole_z).astype(np.float64)  # (K, M)
        V = np.stack(self._hole_var).astype(np.float64)
        cols = np.flatnonzero(np.count_nonzero(~np.isnan(Z), axis=0) >= cfg.min_support)
        if cols.size == 0:
            return empty
        Z, V = Z[:, cols], V[:, cols]
        med = np.nanmedian(Z, axis=0)
        with np.errstate(invalid="ignore"):
            ok = np.abs(Z - med) <= cfg.consistency_sigmas * np.sqrt(V)  # NaN compares False
        W = np.where(ok, 1.0 / np.where(ok, V, 1.0), 0.0)
        wsum = W.sum(axis=0)
        count = np.count_nonzero(ok, axis=0)
        fill = count >= cfg.min_support
        mu = (W[:, fill] * np.where(ok[:, fill], Z[:, fill], 0.0)).sum(axis=0) / wsum[fill]
        return self._hole_idx[cols[fill]], mu, 1.0 / wsum[fill], count[fill]

    def fused(self) -> tuple[np.ndarray, np.ndarray]:
        """The fused keyframe depth and its std.

        Returns:
            ``(depth_m, std_m)``, both (H, W) float32 metres: the inverse-variance weighted depth and its
            std ``1 / sqrt(sum of weights)``; both 0 where there is no (consistent) reading.
        """
        depth = self._mu.copy()
        std = np.zeros_like(depth)
        valid = self._valid0
        std[valid] = 1.0 / np.sqrt(self._wsum[valid])
        idx, mu, var, _ = self._filled_holes()
        depth[idx] = mu
        std[idx] = np.sqrt(var)
        if self._mask is not None:
            depth[self._mask.ravel()] = 0.0
            std[self._mask.ravel()] = 0.0
        shape = (self._h, self._w)
        return depth.reshape(shape).astype(np.float32), std.reshape(shape).astype(np.float32)

    def support(self) -> np.ndarray:
        """(H, W) int32: readings fused per pixel (keyframe's own included; filled holes: neighbours only)."""
        sup = self._support.copy()
        idx, _, _, count = self._filled_holes()
        sup[idx] = count
        return sup.reshape(self._h, self._w)
