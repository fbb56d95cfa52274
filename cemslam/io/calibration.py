"""Camera calibration: pinhole intrinsics (`Intrinsics`) and the ``calibration.txt`` line they are read from.

``calibration.txt`` holds one line ``fx fy cx cy`` (pixels), optionally followed by OpenCV's distortion
coefficients ``k1 k2 p1 p2 [k3 ...]`` (4, 5, 8, 12 or 14 of them), the convention of DROID-SLAM calibration
files; `cemslam.io.undistort` removes that distortion from the frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cemslam.errors import CalibrationError
from cemslam.io.text import read_text, shorten
from cemslam.io.undistort import CALIBRATION_VALUES, distortion_count_ok


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel centres at integer coordinates)."""
        w, h = round(self.width * factor), round(self.height * factor)
        sx, sy = w / self.width, h / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, w, h
        )

    def as_array(self) -> np.ndarray:
        """``[fx, fy, cx, cy]`` (4,) float64."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)

    def matrix(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def _matrix_hint(values: list[float]) -> str:
    """A hint when ``values`` (row-major) look like a 3x3 camera matrix, else ''."""
    if len(values) == 9 and values[1] == values[3] == values[6] == values[7] == 0 and values[8] == 1:
        return (f" (this looks like a 3x3 camera matrix: write one line 'fx fy cx cy', here "
                f"'{values[0]:g} {values[4]:g} {values[2]:g} {values[5]:g}')")
    return ""


Calibration = tuple[tuple[float, float, float, float], tuple[float, ...]]
"""``((fx, fy, cx, cy) pixels, OpenCV distortion coefficients (empty: none))``."""


def split_calibration(values: list[float], source: str) -> Calibration:
    """``fx fy cx cy`` and the distortion coefficients after them (4, 5, 8, 12 or 14, or none).

    Raises:
        CalibrationError: another number of values (the message starts with ``source``).
    """
    if len(values) < 4 or not distortion_count_ok(len(values) - 4):
        raise CalibrationError(f"{source}: expected {CALIBRATION_VALUES}, got {len(values)} values")
    fx, fy, cx, cy = (float(v) for v in values[:4])
    return (fx, fy, cx, cy), tuple(float(v) for v in values[4:])


def read_calibration(path: Path) -> Calibration:
    """Read ``fx fy cx cy`` (pixels) and any distortion coefficients after them from the first non-comment line
    of a calibration file (`split_calibration`: 4, 5, 8, 12 or 14 OpenCV coefficients ``k1 k2 p1 p2 [k3 ...]``).

    Raises:
        CalibrationError: missing or unreadable file, non-numeric or wrong number of values.
    """
    if not path.is_file():
        raise CalibrationError(
            f"{path}: file not found (give intrinsics with --intrinsics 'fx fy cx cy' or dataset.intrinsics)"
        )
    lines = read_text(path, CalibrationError).splitlines()
    for lineno, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise CalibrationError(
                f"{path}:{lineno}: expected numbers 'fx fy cx cy', got {shorten(line)}") from None
        if len(values) == 3:  # maybe a 3x3 matrix over three lines
            rest = [ln.replace(",", " ").split() for ln in lines[lineno: lineno + 2]]
            try:
                values9 = values + [float(v) for r in rest for v in r]
            except ValueError:
                values9 = values
            hint = _matrix_hint(values9)
            if hint:
                raise CalibrationError(f"{path}:{lineno}: expected 'fx fy cx cy' on one line{hint}")
        hint = _matrix_hint(values)
        if hint:
            raise CalibrationError(f"{path}:{lineno}: expected 'fx fy cx cy'{hint}")
        return split_calibration(values, f"{path}:{lineno}")
    raise CalibrationError(f"{path}: no 'fx fy cx cy' line")


def check_intrinsics(fx: float, fy: float, cx: float, cy: float, width: int, height: int, source: str) -> Intrinsics:
    """Validate intrinsics against the image size.

    Raises:
        CalibrationError: non-finite or non-positive focal length, or principal point outside the image.
    """
    vals = np.array([fx, fy, cx, cy], dtype=np.float64)
    if not np.all(np.isfinite(vals)):
        raise CalibrationError(f"{source}: intrinsics must be finite, got {vals.tolist()}")
    if fx <= 0 or fy <= 0:
        raise CalibrationError(f"{source}: focal lengths must be > 0, got fx={fx}, fy={fy}")
    if not (0 <= cx < width and 0 <= cy < height):
        raise CalibrationError(
            f"{source}: principal point ({cx}, {cy}) lies outside the {width}x{height} image"
        )
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(width), int(height))
