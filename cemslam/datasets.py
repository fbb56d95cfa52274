"""TUM RGB-D sequence reader: list files, timestamp association, calibration, lazily streamed frames.

Layout (see README): ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` lines, ``#`` comments),
``rgb/`` and ``depth/`` images (depth: 16-bit PNG, metres = value / depth_scale, 0 = no reading),
optional ``groundtruth.txt`` (TUM trajectory, ``T_world_cam``) and ``calibration.txt`` (``fx fy cx cy``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cemslam.association import associate
from cemslam.errors import CalibrationError, DatasetError

log = logging.getLogger(__name__)


@dataclass
class DatasetConfig:
    """How a sequence is read."""

    depth_scale: float = 5000.0
    """Depth PNG units per metre (TUM: 5000)."""
    max_time_diff_s: float = 0.02
    """Largest rgb/depth timestamp difference accepted by the association, seconds."""
    intrinsics: list[float] | None = None
    """``[fx, fy, cx, cy]`` in pixels; overrides ``calibration.txt`` when set."""
    start: int = 0
    """First associated frame to use."""
    max_frames: int = 0
    """Number of frames to use (0: all)."""
    stride: int = 1
    """Use every n-th associated frame."""

    def __post_init__(self) -> None:
        if self.depth_scale <= 0:
            raise ValueError(f"dataset.depth_scale must be > 0, got {self.depth_scale}")
        if self.max_time_diff_s <= 0:
            raise ValueError(f"dataset.max_time_diff_s must be > 0, got {self.max_time_diff_s}")
        if self.start < 0 or self.max_frames < 0 or self.stride < 1:
            raise ValueError("dataset.start and dataset.max_frames must be >= 0 and dataset.stride >= 1")
        if self.intrinsics is not None and len(self.intrinsics) != 4:
            raise ValueError(f"dataset.intrinsics must be [fx, fy, cx, cy], got {self.intrinsics}")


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


@dataclass
class Frame:
    """One associated RGB-D frame."""

    index: int
    """Position in the (strided) sequence, from 0."""
    timestamp_s: float
    """RGB timestamp, seconds."""
    rgb: np.ndarray
    """(H, W, 3) uint8, RGB order."""
    depth_m: np.ndarray
    """(H, W) float32 metres, 0 where there is no reading."""
    intrinsics: Intrinsics
    rgb_path: Path = field(repr=False, default=Path())


def read_list_file(path: Path) -> tuple[np.ndarray, list[str]]:
    """Read a TUM ``timestamp filename`` list.

    Returns:
        ``(timestamps_s (N,), filenames)``.

    Raises:
        DatasetError: the file is missing, malformed or empty.
    """
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    stamps: list[float] = []
    names: list[str] = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 2:
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename', got {line!r}")
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: bad timestamp {parts[0]!r}") from None
        names.append(parts[1])
    if not stamps:
        raise DatasetError(f"{path}: no entries")
    return np.asarray(stamps, dtype=np.float64), names


def read_calibration(path: Path) -> tuple[float, float, float, float]:
    """Read ``fx fy cx cy`` (pixels) from the first non-comment line of a calibration file.

    Raises:
        CalibrationError: missing file, wrong number of values, or non-positive focal lengths.
    """
    if not path.is_file():
        raise CalibrationError(
            f"{path}: file not found (give intrinsics with --intrinsics 'fx fy cx cy' or dataset.intrinsics)"
        )
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise CalibrationError(f"{path}:{lineno}: expected numbers 'fx fy cx cy', got {line!r}") from None
        if len(values) < 4:
            raise CalibrationError(f"{path}:{lineno}: expected 'fx fy cx cy', got {len(values)} values")
        if len(values) > 4:
            log.warning("%s: ignoring %d values after fx fy cx cy (distortion is not modelled)", path, len(values) - 4)
        return values[0], values[1], values[2], values[3]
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


class TumSequence:
    """A TUM RGB-D folder. Frames are read from disk only when iterated or indexed.

    Args:
        root: the sequence folder.
        config: `DatasetConfig`.

    Raises:
        DatasetError / CalibrationError: on any problem with the folder, lists, images or calibration.
    """

    def __init__(self, root: Path | str, config: DatasetConfig | None = None) -> None:
        self.root = Path(root)
        self.config = config or DatasetConfig()
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: sequence folder not found")
        rgb_t, rgb_names = read_list_file(self.root / "rgb.txt")
        depth_t, depth_names = read_list_file(self.root / "depth.txt")
        ia, ib = associate(rgb_t, depth_t, self.config.max_time_diff_s)
        if ia.size == 0:
            raise DatasetError(
                f"{self.root}: no rgb.txt/depth.txt timestamps match within {self.config.max_time_diff_s} s"
            )
        sel = slice(self.config.start, None, self.config.stride)
        ia, ib = ia[sel], ib[sel]
        if self.config.max_frames:
            ia, ib = ia[: self.config.max_frames], ib[: self.config.max_frames]
        if ia.size == 0:
            raise DatasetError(f"{self.root}: no frames left after start={self.config.start}")
        self.timestamps_s = rgb_t[ia]
        self.depth_timestamps_s = depth_t[ib]
        self._rgb_paths = [self.root / rgb_names[i] for i in ia]
        self._depth_paths = [self.root / depth_names[j] for j in ib]
        log.info("%s: %d associated rgb/depth frames (of %d rgb, %d depth)", self.root, ia.size, rgb_t.size, depth_t.size)
        self.groundtruth_path: Path | None = self.root / "groundtruth.txt"
        if not self.groundtruth_path.is_file():
            self.groundtruth_path = None
        self._intrinsics: Intrinsics | None = None

    def __len__(self) -> int:
        return len(self._rgb_paths)

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the full-resolution images (from the config or ``calibration.txt``)."""
        if self._intrinsics is None:
            first = self._read_rgb(self._rgb_paths[0])
            h, w = first.shape[:2]
            if self.config.intrinsics is not None:
                fx, fy, cx, cy = (float(v) for v in self.config.intrinsics)
                source = "dataset.intrinsics"
            else:
                calib = self.root / "calibration.txt"
                fx, fy, cx, cy = read_calibration(calib)
                source = str(calib)
            self._intrinsics = check_intrinsics(fx, fy, cx, cy, w, h, source)
        return self._intrinsics

    @staticmethod
    def _read_rgb(path: Path) -> np.ndarray:
        if not path.is_file():
            raise DatasetError(f"{path}: image file not found")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(f"{path}: cannot read image (corrupt or unsupported format)")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _read_depth(self, path: Path) -> np.ndarray:
        if not path.is_file():
            raise DatasetError(f"{path}: depth file not found")
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DatasetError(f"{path}: cannot read depth image (corrupt or unsupported format)")
        if raw.ndim != 2:
            raise DatasetError(f"{path}: depth must be a single-channel image, got shape {raw.shape}")
        if raw.dtype != np.uint16:
            raise DatasetError(f"{path}: depth must be 16-bit (got {raw.dtype}); see the README's depth format")
        return raw.astype(np.float32) / np.float32(self.config.depth_scale)

    def frame(self, i: int) -> Frame:
        """Load frame ``i`` (0 <= i < len)."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range [0, {len(self)})")
        rgb = self._read_rgb(self._rgb_paths[i])
        depth = self._read_depth(self._depth_paths[i])
        K = self.intrinsics
        if rgb.shape[:2] != (K.height, K.width):
            raise DatasetError(
                f"{self._rgb_paths[i]}: image is {rgb.shape[1]}x{rgb.shape[0]}, the sequence is {K.width}x{K.height}"
            )
        if depth.shape != rgb.shape[:2]:
            raise DatasetError(
                f"{self._depth_paths[i]}: depth is {depth.shape[1]}x{depth.shape[0]} but its colour image "
                f"{self._rgb_paths[i].name} is {rgb.shape[1]}x{rgb.shape[0]}"
            )
        return Frame(i, float(self.timestamps_s[i]), rgb, depth, K, self._rgb_paths[i])

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)
