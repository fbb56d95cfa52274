"""ScanNet exports (``reader.py`` of the ScanNet tools): ``color/K.jpg``, ``depth/K.png``, ``pose/K.txt``,
``intrinsic/``.

Depth PNGs are millimetres (0: none) at the depth camera's size (640x480), colour is larger (1296x968) and not
registered to it: each colour image is resized to the depth size as it is read and the depth camera's intrinsics
are used (``intrinsic/intrinsic_depth.txt``, a 4x4 matrix), the usual approximation of RGB-D SLAM on ScanNet. Poses
(``pose/K.txt``, 4x4 camera-to-world) are the ground truth; ScanNet marks frames without one by ``-inf``, which are
left out of it. Frame ``k`` is at ``k / 30`` s.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np

from cemslam.errors import CalibrationError, DatasetError, FrameReadError
from cemslam.geometry.trajectory import Trajectory
from cemslam.io.calibration import Calibration, split_calibration
from cemslam.io.list_files import numbered_files
from cemslam.io.tum import TumSequence

log = logging.getLogger(__name__)

FRAME_RATE_HZ = 30.0
_COLOUR = re.compile(r"^(\d+)\.(jpg|png)$")


def colour_files(root: Path) -> list[tuple[int, str]]:
    """``(frame number, path relative to root)`` of the colour images in ``root/color``, by number."""
    return numbered_files(root / "color", _COLOUR, "color/")


class ScanNetSequence(TumSequence):
    """A ScanNet export folder, read like a TUM folder (see the module)."""

    def _lists(self) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
        frames = colour_files(self.root)
        if not frames:
            raise DatasetError(f"{self.root}: no ScanNet colour images (color/K.jpg)")
        t = np.array([k for k, _ in frames], dtype=np.float64) / FRAME_RATE_HZ
        names = [n for _, n in frames]
        depth = [f"depth/{k}.png" for k, _ in frames]
        self._depth_size: tuple[int, int] | None = None
        return t, names, t.copy(), ([""] * len(names) if self.config.rgb_only else depth)

    def _size(self) -> tuple[int, int]:
        """``(width, height)`` of the depth images (the first one's)."""
        if self._depth_size is None:
            path = self._depth_paths.file(0)
            raw = cv2.imdecode(self._read_bytes(path, "depth", 0), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise FrameReadError(f"frame 0: {path}: cannot read depth image", 0)
            self._depth_size = (int(raw.shape[1]), int(raw.shape[0]))
        return self._depth_size

    def _read_rgb(self, path: Path, i: int = -1) -> np.ndarray:  # type: ignore[override]
        return self._decode_rgb(self._read_bytes(path, "image", i), path, i)

    def _fit(self, rgb: np.ndarray) -> np.ndarray:
        w, h = self._size()
        return rgb if rgb.shape[:2] == (h, w) else cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)

    def _decode_rgb(self, data: np.ndarray, path: Path | str, i: int, factor: int = 1) -> np.ndarray:  # type: ignore[override]
        return self._fit(TumSequence._decode_rgb(data, path, i))

    def _reduced_jpeg(self, rgb_data: np.ndarray, factor: int) -> int:
        return 1  # (resized to the depth size: decoded in full)

    def _decode_depth(self, data: np.ndarray, path: Path | str, i: int) -> np.ndarray:
        """Millimetres (``dataset.depth_scale`` does not apply)."""
        raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            raise FrameReadError(f"frame {i}: {path}: ScanNet depth must be a 16-bit single-channel PNG", i)
        return raw.astype(np.float32) / np.float32(1000.0)

    def calibration(self) -> Calibration:
        """``intrinsic/intrinsic_depth.txt`` (unless ``dataset.intrinsics``, ``dataset.camera`` or a
        ``calibration.txt`` is given)."""
        if self.config.intrinsics is not None or self.config.camera or (self.root / "calibration.txt").is_file():
            return super().calibration()
        path = self.root / "intrinsic" / "intrinsic_depth.txt"
        try:
            K = np.loadtxt(path, dtype=np.float64)
        except (OSError, ValueError) as e:
            raise CalibrationError(f"{path}: cannot read the depth intrinsics ({e}); give --intrinsics") from None
        if K.shape not in ((4, 4), (3, 3)):
            raise CalibrationError(f"{path}: expected a 4x4 (or 3x3) matrix, got shape {K.shape}")
        self.calibration_source = str(path)
        return split_calibration([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], str(path))

    def groundtruth(self) -> Trajectory | None:
        """``pose/K.txt`` at the frames' times, frames with a non-finite pose left out; None without poses."""
        stamps, poses = [], []
        for k, _ in colour_files(self.root):
            path = self.root / "pose" / f"{k}.txt"
            if not path.is_file():
                continue
            T = np.loadtxt(path, dtype=np.float64)
            if T.shape == (4, 4) and np.all(np.isfinite(T)):
                stamps.append(k / FRAME_RATE_HZ)
                poses.append(T)
        return Trajectory(np.array(stamps), np.array(poses)) if poses else None
