"""Replica sequences as rendered for NICE-SLAM: ``results/frameXXXXXX.jpg``, ``results/depthXXXXXX.png``, ``traj.txt``.

Depth PNGs hold ``6553.5`` units per metre (0: none); ``traj.txt`` one camera-to-world 4x4 matrix per line
(16 numbers, row-major), the ground truth. No timestamps: frame ``k`` is at ``k / 30`` s (the rendering has no frame
rate; 30 Hz is what its trajectories were made for). Without ``calibration.txt`` (or ``--intrinsics`` / ``--camera``)
the camera is the ``replica`` preset (600, 600, 599.5, 339.5 at 1200x680).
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
DEPTH_UNITS_PER_M = 6553.5
_COLOUR = re.compile(r"^frame(\d+)\.(jpg|png)$")


def colour_files(root: Path) -> list[tuple[int, str]]:
    """``(frame number, path relative to root)`` of the colour images in ``root/results``, by number."""
    return numbered_files(root / "results", _COLOUR, "results/")


class ReplicaSequence(TumSequence):
    """A Replica (NICE-SLAM) sequence folder, read like a TUM folder (see the module)."""

    def _lists(self) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
        frames = colour_files(self.root)
        if not frames:
            raise DatasetError(f"{self.root}: no Replica colour images (results/frameXXXXXX.jpg)")
        t = np.array([k for k, _ in frames], dtype=np.float64) / FRAME_RATE_HZ
        names = [n for _, n in frames]
        depth = [f"results/depth{k:06d}.png" for k, _ in frames]
        return t, names, t.copy(), ([""] * len(names) if self.config.rgb_only else depth)

    def _decode_depth(self, data: np.ndarray, path: Path | str, i: int) -> np.ndarray:
        """``DEPTH_UNITS_PER_M`` units per metre (``dataset.depth_scale`` does not apply)."""
        raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            raise FrameReadError(f"frame {i}: {path}: Replica depth must be a 16-bit single-channel PNG", i)
        return raw.astype(np.float32) / np.float32(DEPTH_UNITS_PER_M)

    def calibration(self) -> Calibration:
        if self.config.intrinsics is not None or self.config.camera or (self.root / "calibration.txt").is_file():
            return super().calibration()
        self.calibration_source = "camera 'replica'"
        return read_preset("replica")

    def groundtruth(self) -> Trajectory | None:
        """``traj.txt``'s poses at the frames' times; None without the file.

        Raises:
            TrajectoryError: a line that is not 16 numbers, or fewer lines than frames.
        """
        path = self.root / "traj.txt"
        if not path.is_file():
            return None
        try:
            rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as e:
            raise TrajectoryError(f"{path}: not 16 numbers per line ({e})") from None
        frames = colour_files(self.root)
        if rows.shape[1] != 16 or len(rows) <= frames[-1][0]:
            raise TrajectoryError(f"{path}: expected a 4x4 matrix (16 numbers) per line for frames 0-{frames[-1][0]}, "
                                  f"got {rows.shape[0]} lines of {rows.shape[1]}")
        idx = np.array([k for k, _ in frames])
        return Trajectory(idx / FRAME_RATE_HZ, rows[idx].reshape(-1, 4, 4))
