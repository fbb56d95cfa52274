"""TUM RGB-D sequence reader: list files, timestamp association, calibration, lazily streamed frames.

Layout (see README): ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` lines, ``#`` comments),
``rgb/`` and ``depth/`` images (depth: 16-bit PNG, metres = value / depth_scale, 0 = no reading),
optional ``groundtruth.txt`` (TUM trajectory, ``T_world_cam``) and ``calibration.txt`` (``fx fy cx cy``, optionally
followed by OpenCV distortion coefficients: the frames are then undistorted, `cemslam.io.undistort`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cemslam.errors import CalibrationError, DatasetError, FrameReadError
from cemslam.geometry.trajectory import Trajectory, read_tum
from cemslam.io.association import associate
from cemslam.io.calibration import Calibration, Intrinsics, check_intrinsics, read_calibration, split_calibration
from cemslam.io.camera_presets import guess_preset, preset_names, read_preset
from cemslam.io.dataset_config import REPEATED_IMAGE_MODES, DatasetConfig
from cemslam.io.list_files import FileList, read_list_file
from cemslam.io.undistort import Undistorter, distortion_text, make_undistorter

__all__ = ["REPEATED_IMAGE_MODES", "Calibration", "DatasetConfig", "Frame", "Intrinsics", "TumSequence",
           "check_intrinsics", "read_calibration", "read_list_file", "split_calibration"]

log = logging.getLogger(__name__)


@dataclass
class Frame:
    """One associated RGB-D frame."""

    index: int
    """Position in the (strided) sequence, from 0."""
    timestamp_s: float
    """RGB timestamp, seconds."""
    rgb: np.ndarray
    """(H, W, 3) uint8, RGB order (undistorted when the calibration has distortion, `TumSequence.undistorter`);
    (H / rgb_factor, W / rgb_factor, 3) when decoded smaller (`TumSequence.frames` ``colour_factor``)."""
    depth_m: np.ndarray | None
    """(H, W) float32 metres, 0 where there is no reading (undistorted like ``rgb``); None when reading colour
    only (``rgb_only``)."""
    intrinsics: Intrinsics
    rgb_file: str = field(repr=False, default="")
    """The colour image's file (a string: a `Path` per frame would intern its parts for the rest of the run)."""
    rgb_factor: int = 1
    """``rgb`` is the colour image shrunk by this integer factor (1: full resolution, the size of ``depth_m`` and
    ``intrinsics``, which are always full resolution)."""
    depth_timestamp_s: float | None = None
    """Depth capture time, seconds, where the input gives one apart from the colour's (None: captured with it)."""

    @property
    def rgb_path(self) -> Path:
        """The colour image's file."""
        return Path(self.rgb_file)


_REDUCED_COLOR = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
"""The decode flags of colour images decoded smaller (JPEG: the decoder scales its DCT), by factor."""


def _uniform(image: np.ndarray) -> bool:
    """Whether every pixel of ``image`` (any shape) has the same value."""
    flat = image.reshape(-1)
    return bool(flat.size == 0 or np.all(flat == flat[0]))


class TumSequence:
    """A TUM RGB-D folder. Frames are read from disk only when iterated or indexed.

    Problems with the folder, the list files or the calibration are fatal (`DatasetError`,
    `CalibrationError`, one line naming the file and line). Problems with one frame's images raise
    `FrameReadError` (a `DatasetError`), which `frames` can skip. When the calibration has distortion
    coefficients, every frame read (`frame`, `frames`) is undistorted (`undistorter`).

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
        rgb_t, rgb_names, depth_t, depth_names = self._lists()
        if self.config.rgb_only:  # colour only: depth.txt and depth/ are not touched, even when present
            depth_t, depth_names = rgb_t, [""] * len(rgb_names)
            ia = ib = np.arange(rgb_t.size)
        else:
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
        self._selected = (ia, ib)  # each frame's place in the colour and depth lists
        self._rgb_paths = FileList(self.root, [rgb_names[i] for i in ia])
        self._depth_paths = FileList(self.root, [depth_names[j] for j in ib])
        log.info("%s: %d associated rgb/depth frames (of %d rgb, %d depth)", self.root, ia.size, rgb_t.size, depth_t.size)
        self.groundtruth_path: Path | None = self.root / "groundtruth.txt"
        if not self.groundtruth_path.is_file():
            self.groundtruth_path = None
        self._intrinsics: Intrinsics | None = None
        self.calibration_source = str(self.root / "calibration.txt")
        """Where `calibration` took the intrinsics from (for messages): a path, ``dataset.intrinsics`` or a camera."""
        self._undistorter: Undistorter | None = None
        self.skipped: list[dict[str, float | int | str]] = []
        """Frames `frames` skipped in its last pass: ``{"frame", "timestamp_s", "reason"}`` each."""
        self.repeated: list[dict[str, float | int | str]] = []
        """Repeated frames `frames` passed over in its last pass (``repeated_images = "interpolate"``):
        ``{"frame", "timestamp_s", "repeats": "colour" | "depth" | "colour+depth", "pose_at_s"}`` each, where
        ``pose_at_s`` is the capture time of the frame's depth image (colour with ``rgb_only``), seconds."""

    def _lists(self) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
        """``(rgb timestamps (N,) s, rgb files, depth timestamps (M,) s, depth files)``, files relative to the root:
        ``rgb.txt`` and ``depth.txt`` (the depth list is not read with ``rgb_only``)."""
        rgb_t, rgb_names = read_list_file(self.root / "rgb.txt")
        if self.config.rgb_only:
            return rgb_t, rgb_names, rgb_t, [""] * len(rgb_names)
        depth_t, depth_names = read_list_file(self.root / "depth.txt")
        return rgb_t, rgb_names, depth_t, depth_names

    def groundtruth(self) -> Trajectory | None:
        """The ground-truth trajectory (``groundtruth.txt``), or None when the sequence has none."""
        return read_tum(self.groundtruth_path) if self.groundtruth_path is not None else None

    def __len__(self) -> int:
        return len(self._rgb_paths)

    def rgb_path(self, i: int) -> Path:
        """The colour image file of associated frame ``i``."""
        return self._rgb_paths[i]

    def depth_path(self, i: int) -> Path:
        """The depth image file of associated frame ``i`` (listed even with ``rgb_only``)."""
        return self._depth_paths[i]

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the full-resolution images (from the config or ``calibration.txt``).

        The image size is that of the first readable colour image (bad leading frames are passed over,
        up to ``max_consecutive_bad_frames``).
        """
        if self._intrinsics is None:
            first_error: FrameReadError | None = None
            for i in range(min(len(self), self.config.max_consecutive_bad_frames)):
                try:
                    h, w = self._read_rgb(self._rgb_paths[i], i).shape[:2]
                    break
                except FrameReadError as e:
                    first_error = first_error or e
            else:  # the loop ran at least once (a sequence has >= 1 frame), so first_error is set
                raise DatasetError(f"{first_error} (no readable colour image among the first frames)")
            (fx, fy, cx, cy), distortion = self.calibration()
            source = self.calibration_source
            K = check_intrinsics(fx, fy, cx, cy, w, h, source)
            if not all(np.isfinite(distortion)):
                raise CalibrationError(f"{source}: distortion coefficients must be finite, got {list(distortion)}")
            self._undistorter = make_undistorter(K.matrix(), distortion, w, h)
            if self._undistorter is not None:
                log.info("%s: undistorting every frame (%s)", source, distortion_text(distortion))
            self._intrinsics = K
        return self._intrinsics

    def calibration(self) -> Calibration:
        """``((fx, fy, cx, cy), distortion coefficients)`` (not checked against the images: see `intrinsics`), from
        the first of: ``dataset.intrinsics``, ``dataset.camera``, ``calibration.txt``, the TUM camera the folder
        names (`guess_preset`, said in one warning). `calibration_source` says which."""
        if self.config.intrinsics is not None:
            self.calibration_source = "dataset.intrinsics"
            return split_calibration(list(self.config.intrinsics), "dataset.intrinsics")
        if self.config.camera:
            self.calibration_source = f"camera {self.config.camera!r}"
            return read_preset(self.config.camera)
        path = self.root / "calibration.txt"
        guess = None if path.is_file() else guess_preset(self.root)
        if guess is None:
            self.calibration_source = str(path)
            try:
                return read_calibration(path)
            except CalibrationError as e:
                if path.is_file():
                    raise
                raise CalibrationError(f"{e}; or name a known camera with --camera "
                                       f"({', '.join(preset_names())})") from None
        name, why = guess
        log.warning("%s: no calibration.txt; %s names TUM's Freiburg %s camera: using its published calibration "
                    "(--camera %s; --intrinsics or a calibration.txt to override)", self.root, why, name[-1], name)
        self.calibration_source = f"camera {name!r} (from {why})"
        return read_preset(name)

    @property
    def undistorter(self) -> Undistorter | None:
        """The remap applied to every frame read (`cemslam.io.undistort`), or None when the calibration has no
        distortion (the images are used as read)."""
        _ = self.intrinsics  # (made with the intrinsics)
        return self._undistorter

    @property
    def distortion(self) -> tuple[float, ...]:
        """The distortion coefficients the frames are undistorted with (empty when they are used as read)."""
        return self.undistorter.coefficients if self.undistorter is not None else ()

    @staticmethod
    def _read_bytes(path: Path | str, what: str, i: int) -> np.ndarray:
        """The bytes of an image file as (N,) uint8; `FrameReadError` if missing, empty or truncated."""
        if not os.path.isfile(path):
            raise FrameReadError(f"frame {i}: {path}: {what} file not found", i)
        try:
            with open(path, "rb") as f:
                data = f.read()
        except OSError as e:
            raise FrameReadError(f"frame {i}: {path}: cannot read {what} file ({e.strerror or e})", i) from None
        if not data:
            raise FrameReadError(f"frame {i}: {path}: empty {what} file", i)
        # Decoders return partial images for truncated files (with a warning on stderr): check the end marker.
        if data.startswith(b"\x89PNG\r\n\x1a\n") and b"IEND" not in data[-1024:]:
            raise FrameReadError(f"frame {i}: {path}: truncated PNG ({len(data)} bytes, no IEND chunk)", i)
        if data.startswith(b"\xff\xd8") and b"\xff\xd9" not in data[-4096:]:
            raise FrameReadError(f"frame {i}: {path}: truncated JPEG ({len(data)} bytes, no end marker)", i)
        return np.frombuffer(data, dtype=np.uint8)

    @classmethod
    def _read_rgb(cls, path: Path, i: int = -1) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of frame ``i``; `FrameReadError` when it cannot be used."""
        return cls._decode_rgb(cls._read_bytes(path, "image", i), path, i)

    @staticmethod
    def _decode_rgb(data: np.ndarray, path: Path | str, i: int, factor: int = 1) -> np.ndarray:
        """(H, W, 3) uint8 RGB image from the file contents ``data`` ((N,) uint8) of ``path``; with ``factor`` 2, 4
        or 8, (H / factor, W / factor, 3) (only for JPEG: see `_reduced_jpeg`)."""
        bgr = cv2.imdecode(data, _REDUCED_COLOR[factor] if factor > 1 else cv2.IMREAD_COLOR)
        if bgr is None:
            raise FrameReadError(f"frame {i}: {path}: cannot read image (corrupt or unsupported format)", i)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _decode_depth(self, data: np.ndarray, path: Path | str, i: int) -> np.ndarray:
        """(H, W) float32 depth, metres, from the file contents ``data`` ((N,) uint8) of ``path``;
        `FrameReadError` when it cannot be used."""
        raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise FrameReadError(f"frame {i}: {path}: cannot read depth image (corrupt or unsupported format)", i)
        if raw.ndim != 2:
            raise FrameReadError(f"frame {i}: {path}: depth must be a single-channel image, got shape {raw.shape}", i)
        if raw.dtype != np.uint16:
            raise FrameReadError(
                f"frame {i}: {path}: depth must be 16-bit (got {raw.dtype}); see the README's depth format", i)
        return raw.astype(np.float32) / np.float32(self.config.depth_scale)

    def frame(self, i: int, colour_factor: int = 1) -> Frame:
        """Load frame ``i`` (0 <= i < len); ``colour_factor`` as in `frames`.

        Raises:
            FrameReadError: an image of this frame is missing, truncated, unreadable, in the wrong format,
                or of another size than the sequence (see `frames` for skipping such frames).
            CalibrationError: the intrinsics are missing or invalid.
        """
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range [0, {len(self)})")
        return self._decode(i, *self._frame_bytes(i), colour_factor)

    def stored_rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``i`` as stored (not undistorted).

        Raises:
            FrameReadError: the colour file is missing or unusable.
        """
        return self._read_rgb(self._rgb_paths[i], i)

    def stored_depth_m(self, i: int) -> np.ndarray:
        """(H, W) float32 depth of frame ``i`` in metres as stored (not undistorted), 0 = no reading.

        Raises:
            FrameReadError: the depth file is missing or unusable; DatasetError: with ``rgb_only``.
        """
        if self.config.rgb_only:
            raise DatasetError(f"{self.root}: no depth (dataset.rgb_only)")
        path = self._depth_paths.file(i)
        return self._decode_depth(self._read_bytes(path, "depth", i), path, i)

    def _frame_bytes(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The undecoded colour and depth files of frame ``i`` ((N,) uint8 each; depth None with ``rgb_only``)."""
        rgb_data = self._read_bytes(self._rgb_paths.file(i), "image", i)
        depth_data = None if self.config.rgb_only else self._read_bytes(self._depth_paths.file(i), "depth", i)
        return rgb_data, depth_data

    def _reduced_jpeg(self, rgb_data: np.ndarray, factor: int) -> int:
        """The factor a frame's colour file ``rgb_data`` is decoded smaller by, for a requested ``factor``: the
        request for a JPEG when the factor is 2, 4 or 8, divides the image size and there is no undistortion (which
        maps full-resolution pixels), else 1."""
        K = self.intrinsics
        if (factor in _REDUCED_COLOR and K.width % factor == 0 and K.height % factor == 0
                and self._undistorter is None and bytes(rgb_data[:3]) == b"\xff\xd8\xff"):
            return factor
        return 1

    def _decode(self, i: int, rgb_data: np.ndarray, depth_data: np.ndarray | None, colour_factor: int = 1) -> Frame:
        """Frame ``i`` from its file contents (see `frame` for the errors; `frames` for ``colour_factor``)."""
        K = self.intrinsics
        f = self._reduced_jpeg(rgb_data, colour_factor) if colour_factor > 1 else 1
        rgb = self._decode_rgb(rgb_data, self._rgb_paths.file(i), i, f)
        if f > 1 and rgb.shape[:2] != (K.height // f, K.width // f):  # its full size is not the sequence's
            rgb = self._decode_rgb(rgb_data, self._rgb_paths.file(i), i)  # (the error below names it)
            f = 1
        if f == 1 and rgb.shape[:2] != (K.height, K.width):
            raise FrameReadError(
                f"frame {i}: {self._rgb_paths[i]}: image is {rgb.shape[1]}x{rgb.shape[0]}, the sequence is "
                f"{K.width}x{K.height} (one sequence must keep one resolution and one calibration)", i
            )
        depth = None if depth_data is None else self._decode_depth(depth_data, self._depth_paths.file(i), i)
        if depth is not None and depth.shape != (K.height, K.width):  # (the colour image's full size)
            raise FrameReadError(
                f"frame {i}: {self._depth_paths[i]}: depth is {depth.shape[1]}x{depth.shape[0]} but its colour "
                f"image {self._rgb_paths[i].name} is {K.width}x{K.height} (depth must be registered "
                "to the colour image)", i
            )
        if self._undistorter is not None:  # (set with the intrinsics above)
            rgb = self._undistorter.rgb(rgb)
            depth = None if depth is None else self._undistorter.depth(depth)
        t_c, t_d = float(self.timestamps_s[i]), float(self.depth_timestamps_s[i])
        return Frame(i, t_c, rgb, depth, K, self._rgb_paths.file(i), f,
                     t_d if depth is not None and t_d != t_c else None)

    def frames(self, skip_bad: bool | None = None, colour_factor: int = 1) -> Iterator[Frame]:
        """Iterate over the frames, optionally skipping bad ones and (``config.repeated_images``) repeated ones.

        A frame is *repeated* when its colour or depth file has the same bytes as the previous frame's (a
        re-sent image: real sensor images never repeat exactly, noise sees to that) and that image is not
        uniform (consecutive black frames or empty depth maps of a blackout are alike without being re-sent). With
        ``repeated_images = "interpolate"`` such frames are not yielded; `repeated` lists them with the
        time their pose belongs to.

        Args:
            skip_bad: skip frames that raise `FrameReadError` (a warning each; recorded in `skipped`);
                ``None``: ``config.skip_bad_frames``.
            colour_factor: for a reader that shrinks the colour image by this factor anyway (the front end's
                working resolution): JPEG colour images are decoded that much smaller, by the decoder's own scaling
                (its DCT at a lower resolution: a 640x480 image at half size in a third of the time of a full
                decode and a shrink). Only for a factor of 2, 4 or 8 that divides the image size, without
                undistortion; the frame's ``rgb_factor`` says which frames were. Other images, and all with 1, are
                decoded at full resolution.

        Raises:
            FrameReadError: a bad frame when not skipping.
            DatasetError: ``config.max_consecutive_bad_frames`` bad frames in a row.
        """
        skip = self.config.skip_bad_frames if skip_bad is None else skip_bad
        drop_repeats = self.config.repeated_images == "interpolate"
        self.skipped = []
        self.repeated = []
        run: list[FrameReadError] = []
        prev: tuple[np.ndarray, np.ndarray | None] | None = None  # the previous readable frame's files
        last: Frame | None = None  # the last frame decoded (what those files hold)
        geometry_s = 0.0  # capture time of the previous frame's depth (colour with rgb_only), seconds
        for i in range(len(self)):
            t_i = float(self.timestamps_s[i])
            try:
                data = self._frame_bytes(i)
                # Uniform images (a blackout: black colour, no depth) repeat without being re-sent.
                same_rgb = (prev is not None and last is not None and np.array_equal(data[0], prev[0])
                            and not _uniform(last.rgb))
                same_depth = (prev is not None and last is not None and last.depth_m is not None
                              and data[1] is not None and np.array_equal(data[1], prev[1])
                              and not _uniform(last.depth_m))
                # The pose of a frame is the pose its depth was captured at: a re-sent depth image keeps the
                # capture time of the frame that first had it.
                geometry_s = geometry_s if (same_depth or (same_rgb and data[1] is None)) else t_i
                if drop_repeats and (same_rgb or same_depth):
                    prev = data
                    run.clear()
                    what = "colour+depth" if same_rgb and same_depth else ("colour" if same_rgb else "depth")
                    self.repeated.append({"frame": i, "timestamp_s": t_i, "repeats": what, "pose_at_s": geometry_s})
                    log.debug("frame %d: %s repeats the previous frame's; interpolated", i, what)
                    continue
                fr = self._decode(i, *data, colour_factor)
            except FrameReadError as e:
                if not skip:
                    raise
                prev = None
                run.append(e)
                self.skipped.append({"frame": i, "timestamp_s": t_i, "reason": str(e)})
                if len(run) >= self.config.max_consecutive_bad_frames:
                    raise DatasetError(
                        f"frames {run[0].frame}-{i}: {len(run)} bad frames in a row, stopping (last: {e}); fix or "
                        "remove them from rgb.txt/depth.txt, or raise dataset.max_consecutive_bad_frames"
                    ) from None
                log.warning("skipping %s", e)
                continue
            prev, last = data, fr
            run.clear()
            yield fr
        if self.repeated:
            log.info("%d frames repeat the previous frame's colour or depth image: not tracked, poses interpolated",
                     len(self.repeated))

    def __iter__(self) -> Iterator[Frame]:
        """Every frame in order; a bad frame raises `FrameReadError` (see `frames` to skip them)."""
        for i in range(len(self)):
            yield self.frame(i)
