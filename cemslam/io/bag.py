"""ROS bags (ROS 1 ``.bag``, ROS 2 folders of ``.db3`` or ``.mcap``) read as RGB-D sequences, with `rosbags`.

`rosbags` is pure Python: no ROS install. The colour and depth topics are found by message type
(``sensor_msgs/Image`` or ``CompressedImage``) and name (``rgb``/``color`` and ``depth``; a depth aligned to colour
first), or given (``dataset.topics``, ``--topics RGB DEPTH``). Frames are paired by header stamps as TUM's
association pairs its lists (nearest first, within ``dataset.max_time_diff_s``) and read one at a time by their
record time: the bag is indexed once, never held in memory.

Depth is converted by its encoding, never by a guessed scale: ``16UC1`` (and ``mono16``) millimetres, ``32FC1``
metres (NaN: no reading), and their ``compressedDepth`` forms (a PNG after a 12-byte header; for ``32FC1`` an
inverse-depth quantisation). The intrinsics and distortion come from the colour topic's ``camera_info``
(``plumb_bob``, ``rational_polynomial``; OpenCV's order), unless ``dataset.intrinsics`` or ``dataset.camera`` is set.
Everything after reading is as for a TUM folder (`cemslam.io.tum.TumSequence`).
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cemslam.errors import CalibrationError, DatasetError, FrameReadError
from cemslam.geometry.trajectory import Trajectory
from cemslam.io.calibration import Calibration, split_calibration
from cemslam.io.tum import TumSequence

log = logging.getLogger(__name__)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
_RAW, _PACKED = b"RAW0", b"CMP0"  # (how a frame's message travels to the decoders: a tag, a header, the data)
_DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")


def is_bag(path: Path) -> bool:
    """A ROS 1 bag file, or a ROS 2 bag folder (``metadata.yaml`` with ``.db3`` or ``.mcap`` files)."""
    if path.is_file():
        return path.suffix == ".bag"
    return path.is_dir() and (path / "metadata.yaml").is_file() and (
        any(path.glob("*.db3")) or any(path.glob("*.mcap")))


def _stamp_s(msg: Any) -> float:
    return float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)


def _camera_info_topic(image_topic: str) -> str:
    base = image_topic[: -len("/compressed")] if image_topic.endswith("/compressed") else image_topic
    base = base[: -len("/compressedDepth")] if base.endswith("/compressedDepth") else base
    return base.rsplit("/", 1)[0] + "/camera_info"


def choose_topics(connections: list[tuple[str, str]], wanted: list[str]) -> tuple[str, str]:
    """``(colour topic, depth topic)`` among ``(topic, msgtype)`` pairs: ``wanted`` when given (two names), else
    by type and name (see the module).

    Raises:
        DatasetError: a wanted topic not there, or no colour / depth image topic (the message lists the topics).
    """
    images = sorted({t for t, m in connections if m in IMAGE_TYPES})
    listing = ", ".join(f"{t} ({m.rsplit('/', 1)[-1]})" for t, m in sorted(set(connections))) or "none"
    if wanted:
        missing = [t for t in wanted if t not in images]
        if missing:
            raise DatasetError(f"no image topic {', '.join(missing)} in the bag (its topics: {listing})")
        return wanted[0], wanted[1]
    depth = [t for t in images if "depth" in t.lower()]
    colour = [t for t in images if t not in depth and any(k in t.lower() for k in ("rgb", "color", "colour", "image"))]
    if not colour or not depth:
        raise DatasetError(f"the bag has no {'colour' if not colour else 'depth'} image topic (its topics: {listing}); "
                           "choose them with --topics RGB DEPTH")

    def rank_depth(t: str) -> tuple[int, int, str]:  # aligned to colour first, raw before compressed
        return (0 if "aligned" in t or "registered" in t else 1, 1 if "compressed" in t else 0, t)

    def rank_colour(t: str) -> tuple[int, str]:
        return (1 if "compressed" in t else 0, t)

    return sorted(colour, key=rank_colour)[0], sorted(depth, key=rank_depth)[0]


class BagSequence(TumSequence):
    """A ROS 1 or ROS 2 bag read as an RGB-D sequence (see the module)."""

    def __init__(self, root: Path | str, config: Any = None) -> None:
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise DatasetError("reading ROS bags needs the rosbags package: pip install rosbags "
                               "(or the project's [bags] extra)") from None
        path = Path(root)
        try:
            self._reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except Exception as e:  # rosbags raises its own errors for truncated or foreign files
            raise DatasetError(f"{path}: cannot read the bag ({type(e).__name__}: {e})") from None
        self._path = path
        self._conns = {c.topic: c for c in self._reader.connections}
        wanted = list(getattr(config, "topics", None) or [])
        self.colour_topic, self.depth_topic = choose_topics([(c.topic, c.msgtype) for c in self._conns.values()],
                                                            wanted)
        self.info_topic = _camera_info_topic(self.colour_topic)
        super().__init__(path if path.is_dir() else path.parent, config)
        self.root = path

    def _index(self, topic: str) -> tuple[np.ndarray, np.ndarray]:
        """``(header stamps (N,) s, record times (N,) ns)`` of a topic's messages, in stamp order."""
        conn = self._conns[topic]
        stamps, times = [], []
        try:
            for _, t_ns, raw in self._reader.messages(connections=[conn]):
                stamps.append(_stamp_s(self._reader.deserialize(raw, conn.msgtype)))
                times.append(t_ns)
        except Exception as e:
            raise DatasetError(f"{self._path}: {topic}: cannot read its messages ({type(e).__name__}: {e}); "
                               "a truncated bag?") from None
        s, t = np.array(stamps, dtype=np.float64), np.array(times, dtype=np.int64)
        order = np.argsort(s, kind="stable")
        s, t = s[order], t[order]
        keep = np.concatenate([[True], np.diff(s) > 0]) if s.size else np.zeros(0, bool)  # (one message per stamp)
        return s[keep], t[keep]

    def _lists(self) -> tuple[np.ndarray, list[str], np.ndarray, list[str]]:
        rgb_s, self._rgb_ns = self._index(self.colour_topic)
        if rgb_s.size == 0:
            raise DatasetError(f"{self._path}: {self.colour_topic} holds no messages")
        names = [f"{self.colour_topic}#{k}" for k in range(rgb_s.size)]
        if self.config.rgb_only:
            self._depth_ns = self._rgb_ns
            return rgb_s, names, rgb_s, [""] * len(names)
        depth_s, self._depth_ns = self._index(self.depth_topic)
        self._check_depth_encoding()
        return rgb_s, names, depth_s, [f"{self.depth_topic}#{k}" for k in range(depth_s.size)]

    def _message(self, topic: str, t_ns: int) -> Any:
        conn = self._conns[topic]
        for _, _, raw in self._reader.messages(connections=[conn], start=int(t_ns), stop=int(t_ns) + 1):
            return self._reader.deserialize(raw, conn.msgtype)
        raise FrameReadError(f"{topic}: no message at {t_ns} ns", -1)

    def _check_depth_encoding(self) -> None:
        if self._depth_ns.size == 0:
            raise DatasetError(f"{self._path}: {self.depth_topic} holds no messages")
        msg = self._message(self.depth_topic, int(self._depth_ns[0]))
        enc = msg.format.split(";")[0].strip() if hasattr(msg, "format") else msg.encoding
        if enc not in _DEPTH_ENCODINGS:
            raise DatasetError(f"{self._path}: {self.depth_topic}: depth encoding {enc!r} is not one cemslam reads "
                               f"({', '.join(_DEPTH_ENCODINGS)}: millimetres or metres)")

    # -- frames: the message of each, packed for the decoders ---------------------------------------------------

    @staticmethod
    def _pack(msg: Any) -> np.ndarray:
        if hasattr(msg, "format"):  # CompressedImage
            fmt = msg.format.encode()
            head = _PACKED + struct.pack("<I", len(fmt)) + fmt
        else:
            enc = msg.encoding.encode()
            head = _RAW + struct.pack("<IIIB", msg.width, msg.height, msg.step, int(msg.is_bigendian)) + \
                struct.pack("<I", len(enc)) + enc
        return np.concatenate([np.frombuffer(head, np.uint8), np.asarray(msg.data, dtype=np.uint8).reshape(-1)])

    def _packed(self, topic: str, t_ns: int, i: int) -> np.ndarray:
        """The message of ``topic`` at record time ``t_ns``, packed for the decoders (frame ``i``, for errors)."""
        try:
            return self._pack(self._message(topic, t_ns))
        except FrameReadError as e:
            raise FrameReadError(f"frame {i}: {e}", i) from None

    def _colour_bytes(self, i: int) -> np.ndarray:
        return self._packed(self.colour_topic, int(self._rgb_ns[self._selected[0][i]]), i)

    def _depth_bytes(self, i: int) -> np.ndarray:
        return self._packed(self.depth_topic, int(self._depth_ns[self._selected[1][i]]), i)

    def _frame_bytes(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        return self._colour_bytes(i), None if self.config.rgb_only else self._depth_bytes(i)

    def stored_depth_m(self, i: int) -> np.ndarray:
        if self.config.rgb_only:
            raise DatasetError(f"{self._path}: no depth (dataset.rgb_only)")
        return self._decode_depth(self._depth_bytes(i), self._depth_paths.file(i), i)

    def _read_rgb(self, path: Path, i: int = -1) -> np.ndarray:  # type: ignore[override]
        return self._decode_rgb(self._colour_bytes(max(i, 0)), path, i)

    @staticmethod
    def _unpack(data: np.ndarray) -> tuple[str, dict[str, Any], np.ndarray]:
        b = data.tobytes()
        if b[:4] == _PACKED:
            (n,) = struct.unpack_from("<I", b, 4)
            return "packed", {"format": b[8: 8 + n].decode()}, data[8 + n:]
        w, h, step, big = struct.unpack_from("<IIIB", b, 4)
        (n,) = struct.unpack_from("<I", b, 17)
        return "raw", {"width": w, "height": h, "step": step, "big": bool(big),
                       "encoding": b[21: 21 + n].decode()}, data[21 + n:]

    @staticmethod
    def _decode_rgb(data: np.ndarray, path: Path | str, i: int, factor: int = 1) -> np.ndarray:
        kind, head, payload = BagSequence._unpack(data)
        if kind == "packed":
            bgr = cv2.imdecode(payload, cv2.IMREAD_COLOR)
            if bgr is None:
                raise FrameReadError(f"frame {i}: {path}: cannot decode the compressed image ({head['format']})", i)
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        enc, w, h, step = head["encoding"], head["width"], head["height"], head["step"]
        if enc not in _COLOUR_ENCODINGS:
            raise FrameReadError(f"frame {i}: {path}: colour encoding {enc!r} is not one cemslam reads "
                                 f"({', '.join(_COLOUR_ENCODINGS)})", i)
        ch = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}[enc]
        if payload.size < h * step or step < w * ch:
            raise FrameReadError(f"frame {i}: {path}: image data too short for {w}x{h} {enc}", i)
        img = payload[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
        conv = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
                "mono8": cv2.COLOR_GRAY2RGB}[enc]
        return np.ascontiguousarray(img) if conv is None else cv2.cvtColor(img, conv)

    def _decode_depth(self, data: np.ndarray, path: Path | str, i: int) -> np.ndarray:
        """By encoding: millimetres (16UC1, mono16) or metres (32FC1, NaN and inf: no reading), raw or
        compressedDepth; ``dataset.depth_scale`` does not apply."""
        kind, head, payload = self._unpack(data)
        if kind == "packed":
            return self._compressed_depth(head["format"], payload, path, i)
        enc, w, h, step = head["encoding"], head["width"], head["height"], head["step"]
        size = 4 if enc == "32FC1" else 2
        if enc not in _DEPTH_ENCODINGS or payload.size < h * step or step < w * size:
            raise FrameReadError(f"frame {i}: {path}: depth {enc!r} {w}x{h} is not readable", i)
        dtype = np.dtype(np.float32 if enc == "32FC1" else np.uint16).newbyteorder(">" if head["big"] else "<")
        raw = payload[: h * step].reshape(h, step)[:, : w * size].copy().view(dtype).reshape(h, w)
        if enc == "32FC1":
            d = raw.astype(np.float32)
            d[~np.isfinite(d) | (d < 0)] = 0.0
            return d
        return raw.astype(np.float32) / np.float32(1000.0)

    @staticmethod
    def _compressed_depth(fmt: str, payload: np.ndarray, path: Path | str, i: int) -> np.ndarray:
        """``compressedDepth``: a 12-byte header (format enum, depthQuantA, depthQuantB) then a PNG."""
        enc = fmt.split(";")[0].strip()
        if "compressedDepth" not in fmt or payload.size < 12:
            raise FrameReadError(f"frame {i}: {path}: depth compressed as {fmt!r} (only compressedDepth is read)", i)
        _, quant_a, quant_b = struct.unpack_from("<iff", payload.tobytes(), 0)
        img = cv2.imdecode(payload[12:], cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16:
            raise FrameReadError(f"frame {i}: {path}: cannot decode the compressedDepth PNG", i)
        if enc == "32FC1":  # inverse depth: z = quant_a / (v - quant_b), 0 = no reading
            v = img.astype(np.float32)
            d = np.where(img > 0, np.float32(quant_a) / np.maximum(v - np.float32(quant_b), np.float32(1e-6)), 0.0)
            return d.astype(np.float32)
        return img.astype(np.float32) / np.float32(1000.0)

    # -- calibration and ground truth -------------------------------------------------------------------------------

    def calibration(self) -> Calibration:
        """From ``dataset.intrinsics`` or ``dataset.camera``, else the colour topic's ``camera_info``.

        Raises:
            CalibrationError: none of them (the message names ``--intrinsics``), or a distortion model other than
                ``plumb_bob`` / ``rational_polynomial`` with non-zero coefficients.
        """
        if self.config.intrinsics is not None or self.config.camera:
            return super().calibration()
        conn = self._conns.get(self.info_topic)
        if conn is None or conn.msgtype != CAMERA_INFO:
            infos = sorted(t for t, c in self._conns.items() if c.msgtype == CAMERA_INFO)
            conn = self._conns[infos[0]] if len(infos) == 1 else None
        if conn is None:
            raise CalibrationError(f"{self._path}: no camera_info for {self.colour_topic}: give the intrinsics with "
                                   "--intrinsics 'fx fy cx cy [k1 k2 p1 p2 ...]' or --camera")
        for _, _, raw in self._reader.messages(connections=[conn]):
            msg = self._reader.deserialize(raw, conn.msgtype)
            break
        else:
            raise CalibrationError(f"{self._path}: {conn.topic} holds no messages: give --intrinsics")
        K, D = np.asarray(msg.K if hasattr(msg, "K") else msg.k, float), np.asarray(
            msg.D if hasattr(msg, "D") else msg.d, float)
        model = msg.distortion_model
        if model not in ("plumb_bob", "rational_polynomial", "") and np.any(D != 0):
            raise CalibrationError(f"{conn.topic}: distortion model {model!r} is not OpenCV's; undistort the images "
                                   "or give --intrinsics")
        coeffs = [float(v) for v in D] if np.any(D != 0) else []
        if coeffs and len(coeffs) not in (4, 5, 8, 12, 14):
            coeffs = (coeffs + [0.0] * 14)[: 8 if len(coeffs) > 5 else 5]
        self.calibration_source = f"{conn.topic}"
        return split_calibration([float(K[0]), float(K[4]), float(K[2]), float(K[5]), *coeffs], conn.topic)

    def groundtruth(self) -> Trajectory | None:
        """None: a bag's poses (``/tf``) are not read as ground truth."""
        return None

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()

    def __del__(self) -> None:
        try:
            self._reader.close()
        except Exception:  # (at interpreter exit, or never opened)
            pass

