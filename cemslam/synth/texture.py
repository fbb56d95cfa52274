"""`SolidTexture`: the solid 3D procedural texture (value noise, stripes, checkers), footprint-filtered.

Colours are evaluated at 3D points (world coordinates for static geometry, object coordinates for moving
boxes), so a surface point looks the same from every view. Every octave and band edge is low-pass filtered by
the pixel footprint (a "mip-map" in 3D) so fine detail does not alias.
"""

from __future__ import annotations

import numpy as np

_HASH_BITS = 12
_OCTAVE_CELLS_M = (0.5, 0.2, 0.08, 0.032, 0.013)  # value-noise cell sizes, metres
_OCTAVE_AMPS = (0.38, 0.26, 0.18, 0.13, 0.1)
_COLOUR_OCTAVES = 2  # the hue-mix field uses only the coarse octaves


class SolidTexture:
    """Multi-octave 3D value noise (hashed lattice), footprint-filtered, plus stripes and checkers."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.tables = [rng.uniform(0.0, 1.0, size=1 << _HASH_BITS).astype(np.float32) for _ in range(2)]
        self.octave_offsets = rng.uniform(0.0, 100.0, size=(len(_OCTAVE_CELLS_M), 3)).astype(np.float32)

    def _noise(self, x: np.ndarray, cols: int) -> list[np.ndarray]:
        """Value noise at lattice coordinates ``x`` (N, 3) float32; returns ``cols`` arrays (N,) in [0, 1]."""
        xf = np.floor(x)
        fr = x - xf
        fr = fr * fr * (np.float32(3.0) - np.float32(2.0) * fr)  # smoothstep fade
        xi = xf.astype(np.int32)
        with np.errstate(over="ignore"):
            hx = xi[:, 0] * np.int32(73856093)
            hy = xi[:, 1] * np.int32(19349663)
            hz = xi[:, 2] * np.int32(83492791)
            hx1 = hx + np.int32(73856093)
            hy1 = hy + np.int32(19349663)
            hz1 = hz + np.int32(83492791)
        mask = np.int32((1 << _HASH_BITS) - 1)
        idx = []
        for a in (hx, hx1):
            for b in (hy, hy1):
                ab = a ^ b
                idx.append(((ab ^ hz) & mask, (ab ^ hz1) & mask))
        fx, fy, fz = fr[:, 0], fr[:, 1], fr[:, 2]
        out = []
        for col in range(cols):
            tab = self.tables[col]
            c = [(np.take(tab, i0), np.take(tab, i1)) for i0, i1 in idx]
            z = [lo + fz * (hi - lo) for lo, hi in c]  # corners (x, y) = 00, 01, 10, 11
            y0 = z[0] + fy * (z[1] - z[0])
            y1 = z[2] + fy * (z[3] - z[2])
            out.append(y0 + fx * (y1 - y0))
        return out

    def shade(
        self,
        p: np.ndarray,
        footprint: np.ndarray,
        base: np.ndarray,
        alt: np.ndarray,
        stripe_dir: np.ndarray,
        stripe_period: np.ndarray,
        stripe_duty: np.ndarray,
        checker_m: np.ndarray,
    ) -> np.ndarray:
        """Albedo (N, 3) in [0, 1] at texture-space points.

        Args:
            p: (N, 3) texture-space points (object or world frame plus the material offset), metres.
            footprint: (N,) size of the pixel's footprint on the surface, metres (low-pass width).
            base, alt: (N, 3) the two colours mixed by the coarse noise.
            stripe_dir: (N, 3) unit stripe normals; stripe_period (N,) metres (0 = none);
                stripe_duty (N,) fraction of a period that is dark.
            checker_m: (N,) checkerboard tile size, metres (0 = none).
        """
        n = p.shape[0]
        lum = np.full(n, 0.5, dtype=np.float32)
        mix = np.full(n, 0.5, dtype=np.float32)
        fp = footprint.astype(np.float32)
        for o, (cell, amp) in enumerate(zip(_OCTAVE_CELLS_M, _OCTAVE_AMPS, strict=True)):
            # Fade an octave out when its cell spans fewer than ~3 pixels (fully gone at 1.5 px).
            weight = np.clip((np.float32(cell) / fp - np.float32(1.5)) / np.float32(1.5), 0.0, 1.0)
            sel = np.flatnonzero(weight > 0)
            if sel.size == 0:
                continue
            cols = 2 if o < _COLOUR_OCTAVES else 1
            full = sel.size == n
            pts = p if full else p[sel]
            vals = self._noise(pts * np.float32(1.0 / cell) + self.octave_offsets[o], cols)
            wsel = np.float32(amp) * (weight if full else weight[sel])
            if full:
                lum += wsel * (vals[0] - np.float32(0.5))
            else:
                lum[sel] += wsel * (vals[0] - np.float32(0.5))
            if cols == 2:
                if full:
                    mix += np.float32(1.6) * wsel * (vals[1] - np.float32(0.5))
                else:
                    mix[sel] += np.float32(1.6) * wsel * (vals[1] - np.float32(0.5))
        lum = lum[:, None]
        mix = mix[:, None]
        m = np.clip(mix, 0.0, 1.0)
        m = m * m * (3.0 - 2.0 * m)
        albedo = (base + m * (alt - base)) * np.clip(0.45 + 1.2 * lum, 0.05, 1.6)
        # Stripes: signed distance to the band edge, anti-aliased over the footprint.
        has = stripe_period > 0
        if np.any(has):
            per = np.where(has, stripe_period, 1.0)
            u = np.einsum("ij,ij->i", p, stripe_dir) / per
            cov = band_coverage(u, stripe_duty, per, footprint) * has
            albedo *= (1.0 - 0.6 * cov)[:, None]
        has = checker_m > 0
        if np.any(has):
            tile = np.where(has, checker_m, 1.0)
            a = band_coverage(p[:, 0] / tile, np.full(n, 0.5), tile, footprint)
            b = band_coverage(p[:, 1] / tile, np.full(n, 0.5), tile, footprint)
            chk = (0.5 - 2.0 * (a - 0.5) * (b - 0.5)) * has
            albedo *= (1.0 - 0.4 * chk)[:, None]
        return albedo


def band_coverage(u: np.ndarray, duty: np.ndarray, period: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Fraction (N,) of a pixel footprint inside the bands ``frac(u) < duty``; u in periods."""
    t = u - np.floor(u)
    inside = t < duty
    d_in = np.minimum(t, duty - t)
    d_out = np.minimum(t - duty, 1.0 - t)
    signed_m = np.where(inside, d_in, -d_out) * period
    return np.clip(0.5 + signed_m / np.maximum(footprint, 1e-6), 0.0, 1.0)
