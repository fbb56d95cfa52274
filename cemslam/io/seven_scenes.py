"""Microsoft 7-Scenes sequences as they are downloaded: ``frame-XXXXXX.color.png``, ``.depth.png``, ``.pose.txt``.

A sequence folder (``chess/seq-01``) holds per frame a colour PNG, a 16-bit depth PNG in millimetres (65535: no
reading) and a 4x4 camera-to-world pose (the ground truth, KinectFusion's). There are no timestamps: frames are
30 Hz, so frame ``k`` is at ``k / 30`` s. Without ``calibration.txt`` (or ``--intrinsics`` / ``--camera``) the
camera is the ``7scenes`` preset (585, 585, 320, 240). Everything after reading is as for a TUM folder
(`cemslam.io.tum.TumSequence`).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np

from cemslam.errors import DatasetError, FrameReadError, TrajectoryError
from cemslam.geometry.trajectory import Trajectory
from cemslam.io.calibration import Calibration
from cemslam.io.camera_presets import read_preset
from cemslam.io.list_files import numbered_files
from cemslam.io.tum import TumSequence

log = logging.getLogger(__name__)

FRAME_RATE_HZ = 30.0
"""7-Scenes' Kinect frame rate: frame ``k`` is at ``k / FRAME_RATE_HZ`` seconds."""
NO_DEPTH_MM = 65535
"""The depth value of a pixel without a reading."""
_COLOUR = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")


def colour_files(root: Path) -> list[tuple[int, str]]:
    """``(frame number, file name)`` of the colour images in ``root``, by number."""
    return numbered_files(root, _COLOUR)


class SevenScenesSequence(TumSequence):
    """A 7-Scenes sequence folder, read like a TUM folder (see the module)."""

    def _lists(self) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
        frames = colour_files(self.root)
        if not frames:
            raise DatasetError(f"{self.root}: no 7-Scenes colour images (frame-XXXXXX.color.png)")
        numbers = np.array([k for k, _ in frames], dtype=np.float64)
        t = numbers / FRAME_RATE_HZ
        names = [name for _, name in frames]
        depth = [f"frame-{k:06d}.depth.png" for k, _ in frames]
        return t, names, t.copy(), ([""] * len(names) if self.config.rgb_only else depth)

    def _decode_depth(self, data: np.ndarray, path: Path | str, i: int) -> np.ndarray:
        """Millimetres (``NO_DEPTH_MM``: none) to metres; ``dataset.depth_scale`` does not apply (the unit is the
        layout's)."""
        raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise FrameReadError(f"frame {i}: {path}: cannot read depth image (corrupt or unsupported format)", i)
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise FrameReadError(f"frame {i}: {path}: 7-Scenes depth must be a 16-bit single-channel PNG "
                                 f"(got {raw.dtype}, shape {raw.shape})", i)
        depth = raw.astype(np.float32) / np.float32(1000.0)
        depth[raw == NO_DEPTH_MM] = 0.0
        return depth

    def calibration(self) -> Calibration:
        if self.config.intrinsics is not None or self.config.camera or (self.root / "calibration.txt").is_file():
            return super().calibration()
        self.calibration_source = "camera '7scenes'"
        log.info("%s: no calibration.txt; using the 7-Scenes camera (585, 585, 320, 240)", self.root)
        return read_preset("7scenes")

    def groundtruth(self) -> Trajectory | None:
        """The ``frame-XXXXXX.pose.txt`` poses (camera-to-world), at the frames' times; None when a frame has none.

        Raises:
            TrajectoryError: a pose file that is not a 4x4 rigid transform.
        """
        frames = colour_files(self.root)
        poses = []
        for k, _ in frames:
            path = self.root / f"frame-{k:06d}.pose.txt"
            if not path.is_file():
                return None
            try:
                T = np.loadtxt(path, dtype=np.float64)
            except ValueError as e:
                raise TrajectoryError(f"{path}: not a 4x4 matrix ({e})") from None
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise TrajectoryError(f"{path}: expected a 4x4 camera-to-world matrix, got shape {T.shape}")
            poses.append(T)
        if not poses:
            return None
        return Trajectory(np.array([k for k, _ in frames], dtype=np.float64) / FRAME_RATE_HZ, np.array(poses))
