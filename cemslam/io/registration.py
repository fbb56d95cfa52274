"""How far the depth image of a frame is off its colour image: the shift that lines up depth and colour edges.

The occluding contours of the depth image (the near side of a depth discontinuity) are object outlines, which
show in the colour image as intensity edges. For a registered frame the colour edges lie on them; for depth
shifted against the colour, taken at another time, or of another camera, they lie off by the offset that a
search over image shifts finds. A mild scale difference between the two cameras (7-Scenes' depth is ~10 %
larger than its colour image) is searched over too, so it does not show up as a shift.

All of it runs at a working width of about `WORK_WIDTH` pixels (the image is shrunk by an integer factor).
Measured on good and misregistered data: docs/input.md ("Colour and depth not lined up").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cemslam.geometry.resolution import shrink, working_resolution

WORK_WIDTH = 320
"""Images wider than this are shrunk by the integer factor ``round(W / WORK_WIDTH)`` first."""
MAX_SHIFT_PX = 24
"""Largest shift searched, in x and in y, pixels at working resolution."""
ZOOMS = tuple(float(z) for z in np.exp(np.linspace(-np.log(1.15), np.log(1.15), 7)))
"""Scale factors of the depth contours about the principal point searched with every shift (1 / 1.15 to 1.15,
evenly in log scale, 1 included)."""
EDGE_JUMP = 0.1
"""A depth pixel is on an occluding contour when a 3x3 neighbour is this much farther (relative)."""
MIN_EDGE_PIXELS = 50
"""Frames with fewer contour pixels (at working resolution) give no offset."""


@dataclass(frozen=True)
class RegistrationOffset:
    """The best match of one frame's depth contours on its colour edges."""

    dx: int
    """Shift of the depth contours onto the colour edges, pixels at working resolution (x right)."""
    dy: int
    """The same, y down."""
    zoom: float
    """Scale of the depth contours about the principal point at the best match."""
    edge_pixels: int
    """Number of depth contour pixels."""

    @property
    def shift_px(self) -> float:
        """Length of the shift ``(dx, dy)``, pixels at working resolution."""
        return float(np.hypot(self.dx, self.dy))


def depth_contours(depth_m: np.ndarray) -> np.ndarray:
    """(h, w) bool: valid pixels of ``depth_m`` ((h, w) metres, 0 = invalid) with a valid 3x3 neighbour
    more than `EDGE_JUMP` farther (the near side of a depth discontinuity)."""
    far = cv2.dilate(depth_m.astype(np.float32), np.ones((3, 3), np.uint8))
    return (depth_m > 0) & (far > (1.0 + EDGE_JUMP) * depth_m)


def colour_edge_strength(gray: np.ndarray) -> np.ndarray:
    """(h, w) float32: the gradient magnitude of ``gray`` ((h, w) uint8), smoothed, over its local mean (edges
    that stand out from their surroundings score high, texture everywhere scores about 1)."""
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)
    m = cv2.GaussianBlur(np.sqrt(gx * gx + gy * gy), (0, 0), 1.5)
    return m / (cv2.GaussianBlur(m, (0, 0), 8.0) + 0.5 * float(m.mean()) + 1e-6)


def match_offset(gray: np.ndarray, depth_m: np.ndarray, cx: float, cy: float) -> RegistrationOffset | None:
    """The shift (within `MAX_SHIFT_PX`) and zoom (`ZOOMS`) that put the depth contours on the strongest colour
    edges (largest mean `colour_edge_strength` along them), or None with fewer than `MIN_EDGE_PIXELS` contours.

    Args:
        gray: (h, w) uint8; depth_m: (h, w) float32 metres, 0 = invalid; ``cx, cy``: principal point, pixels.
    """
    if gray.ndim != 2 or depth_m.shape != gray.shape:
        raise ValueError(f"need (h, w) gray and depth of the same size, got {gray.shape} and {depth_m.shape}")
    contours = depth_contours(depth_m).astype(np.float32)
    n = int(contours.sum())
    if n < MIN_EDGE_PIXELS:
        return None
    r = MAX_SHIFT_PX
    strength = colour_edge_strength(gray)
    padded = cv2.copyMakeBorder(strength, r, r, r, r, cv2.BORDER_CONSTANT, value=float(strength.mean()))
    h, w = gray.shape
    best = (-np.inf, 0, 0, 1.0)
    for z in ZOOMS:
        A = np.array([[z, 0.0, cx - z * cx], [0.0, z, cy - z * cy]], np.float32)
        scaled = cv2.warpAffine(contours, A, (w, h), flags=cv2.INTER_NEAREST)
        # score[r + dy, r + dx] = mean strength at the contour pixels moved by (dx, dy)
        score = cv2.matchTemplate(padded, scaled, cv2.TM_CCORR) / max(float(scaled.sum()), 1.0)
        iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
        if score[iy, ix] > best[0]:
            best = (float(score[iy, ix]), int(ix) - r, int(iy) - r, z)
    return RegistrationOffset(best[1], best[2], best[3], n)


def frame_offset(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray) -> RegistrationOffset | None:
    """`match_offset` of a full-resolution frame at working resolution (`WORK_WIDTH`).

    Args:
        rgb: (H, W, 3) uint8 RGB; depth_m: (H, W) float32 metres, 0 = invalid; intrinsics: (4,) ``fx, fy, cx,
            cy`` of the full-resolution image, pixels.
    """
    depth, K, f = working_resolution(rgb, depth_m, intrinsics, WORK_WIDTH)
    gray = shrink(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), f, depth.shape)
    return match_offset(gray, depth, float(K[2]), float(K[3]))
