"""Lens distortion: the accepted coefficient vectors, and the one remap per sequence that removes it.

``calibration.txt`` (and ``dataset.intrinsics``) may follow ``fx fy cx cy`` with OpenCV's distortion
coefficients, in OpenCV's order (the one of DROID-SLAM calibration files): ``k1 k2 p1 p2 [k3 [k4 k5 k6
[s1 s2 s3 s4 [tx ty]]]]``. An `Undistorter` holds the pixel maps of ``cv2.initUndistortRectifyMap``,
computed once per sequence with the new camera matrix equal to the given one, so the pinhole intrinsics the
rest of the pipeline uses stay exactly as given. Colour is resampled bilinearly; depth by nearest neighbour,
so every output depth is one of the input depths (no blending across depth edges, 0 = no reading stays 0).
Pixels that map outside the image get depth 0 (no reading); their colour repeats the nearest edge pixel, since
black corners would be strong edges that stay put in the image while the scene moves, for the flow and the
loop-closure features to lock on to (measured on TUM fr1/rpy and Bonn: benchmarks/RESULTS.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

DISTORTION_COUNTS = (4, 5, 8, 12, 14)
"""Accepted numbers of distortion coefficients (OpenCV's models)."""
COEFFICIENT_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty")
"""Names of the coefficients, in OpenCV's order."""


CALIBRATION_VALUES = ("4 values 'fx fy cx cy', or 8, 9, 12, 16 or 18 values: 'fx fy cx cy' followed by OpenCV's "
                      "distortion coefficients 'k1 k2 p1 p2 [k3 ...]'")
"""What a calibration line (``calibration.txt``, ``dataset.intrinsics``) may hold, for messages."""


def distortion_count_ok(n: int) -> bool:
    """Whether ``n`` distortion coefficients (after ``fx fy cx cy``; 0: none) are accepted."""
    return n == 0 or n in DISTORTION_COUNTS


def distortion_text(coefficients: Sequence[float]) -> str:
    """``"k1 = 0.2624, k2 = -0.9531, ..."``."""
    return ", ".join(f"{name} = {float(c):g}" for name, c in zip(COEFFICIENT_NAMES, coefficients, strict=False))


def distortion_report(coefficients: Sequence[float]) -> dict[str, Any]:
    """The report's ``lens_distortion`` section: ``{"undistorted": bool, "coefficients": {"k1": ..., ...}}``
    (no coefficients when the images are used as read)."""
    named = {name: float(c) for name, c in zip(COEFFICIENT_NAMES, coefficients, strict=False)}
    return {"undistorted": any(c != 0 for c in coefficients), "coefficients": named}


class Undistorter:
    """Removes lens distortion from the images of one camera with one precomputed remap.

    Args:
        camera_matrix: (3, 3) pinhole camera matrix, pixels; the undistorted images keep it.
        coefficients: OpenCV distortion coefficients (4, 5, 8, 12 or 14 of them, see `DISTORTION_COUNTS`).
        width, height: image size, pixels.

    Raises:
        ValueError: a camera matrix that is not (3, 3), a wrong number of coefficients, or a bad image size.
    """

    def __init__(self, camera_matrix: np.ndarray, coefficients: Sequence[float], width: int, height: int) -> None:
        K = np.asarray(camera_matrix, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera_matrix must be (3, 3), got {K.shape}")
        dist = np.asarray(coefficients, dtype=np.float64).reshape(-1)
        if dist.size not in DISTORTION_COUNTS:
            raise ValueError(f"expected {', '.join(map(str, DISTORTION_COUNTS))} distortion coefficients, "
                             f"got {dist.size}")
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.coefficients = tuple(float(c) for c in dist)
        self.width, self.height = int(width), int(height)
        # (H, W) float32 each: the distorted-image pixel every undistorted pixel is read from (nearest: rounded).
        self._map_x, self._map_y = cv2.initUndistortRectifyMap(K, dist, None, K, (self.width, self.height),
                                                               cv2.CV_32FC1)
        # The same in OpenCV's fixed-point form (1/32 pixel), for the bilinear colour remap: twice as fast.
        self._map_xy, self._map_frac = cv2.convertMaps(self._map_x, self._map_y, cv2.CV_16SC2)

    def _check(self, image: np.ndarray) -> None:
        if image.shape[:2] != (self.height, self.width):
            raise ValueError(f"image is {image.shape[1]}x{image.shape[0]} (shape {image.shape}), the undistortion "
                             f"maps are for {self.width}x{self.height}")

    def rgb(self, image: np.ndarray) -> np.ndarray:
        """Undistorted colour (bilinear; pixels from outside the image repeat its nearest edge pixel).

        Args:
            image: (H, W, C) or (H, W) image, any OpenCV dtype (uint8 RGB in the pipeline).

        Returns:
            The same shape and dtype.
        """
        self._check(image)
        return cv2.remap(image, self._map_xy, self._map_frac, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Undistorted depth (nearest neighbour: every value is one of the input's; 0 outside the image).

        Args:
            depth: (H, W) depth, float32 metres or uint16 raw units; 0 = no reading.

        Returns:
            (H, W), the same dtype.
        """
        self._check(depth)
        if depth.ndim != 2:
            raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
        return cv2.remap(depth, self._map_x, self._map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)


def make_undistorter(camera_matrix: np.ndarray, coefficients: Sequence[float], width: int, height: int
                     ) -> Undistorter | None:
    """An `Undistorter`, or None when there are no coefficients or all are zero (the images are used as read)."""
    if not any(float(c) != 0.0 for c in coefficients):
        return None
    return Undistorter(camera_matrix, coefficients, width, height)
