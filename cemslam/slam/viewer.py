"""A run in the Rerun viewer (``cemslam run --rerun``) or as a Rerun recording (``--rrd FILE``): a `RunObserver`.

Logged on the ``frame`` sequence timeline (the tracker's frame index), under `ENTITIES`:

* every frame: the camera (``world/camera``: its pinhole at working resolution, once, and ``T_world_cam`` of the
  online estimate);
* every ``viewer.every``-th frame: the online trajectory so far, the colour image, the depth, the flow from the
  previous frame (an HSV image or arrows) and, from ``cemnet2``, the dynamic mask, all at working resolution;
* keyframes (points at their online estimates, as they are made) and loop closures (lines between the two
  keyframes' online estimates);
* the ground truth (when there is one), anchored at the first frame's pose;
* at the end, the raw and the optimized trajectories and the fused map (with ``--map``).

The tracking thread only copies what it hands over (small arrays) into a queue; a worker thread reads the colour
image (when the front end did not keep it), codes the images and calls Rerun. Image frames beyond
``viewer.max_pending_images`` waiting are dropped (and counted), so logging never holds tracking up. The Rerun SDK
is imported only by `open_viewer` (an optional dependency: ``pip install "cemslam[viewer]"``).
"""

from __future__ import annotations

import logging
import queue
import re
import socket
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from cemslam.config import ViewerConfig
from cemslam.errors import CemslamError
from cemslam.geometry.lie import R_to_quat_xyzw
from cemslam.slam.viewer_images import flow_arrows, flow_to_rgb, jpeg

if TYPE_CHECKING:
    from cemslam.backend.loop_closure import LoopClosure
    from cemslam.frontend.odometry import PreparedFrame
    from cemslam.geometry.trajectory import Trajectory
    from cemslam.io.tum import TumSequence

__all__ = ["ENTITIES", "INSTALL_HINT", "RerunViewer", "ViewerError", "import_rerun", "open_viewer", "recording_summary"]

log = logging.getLogger(__name__)

MIN_RERUN = (0, 46)
INSTALL_HINT = 'pip install "cemslam[viewer]" (or pip install "rerun-sdk>=0.46")'
RRD_HINT = "--rrd FILE writes a recording instead, to open with 'rerun FILE'"
TIMELINE = "frame"
ENTITIES = {
    "camera": "world/camera",
    "image": "world/camera/image",
    "depth": "world/camera/depth",
    "dynamic_mask": "world/camera/dynamic_mask",
    "flow_arrows": "world/camera/flow",
    "flow": "flow",
    "online": "world/trajectory/online",
    "raw": "world/trajectory/raw",
    "optimized": "world/trajectory/optimized",
    "ground_truth": "world/trajectory/ground_truth",
    "keyframes": "world/keyframes",
    "loops": "world/loops",
    "map": "world/map",
}
"""Entity path of each thing logged (the online trajectory is split into ``online/<n>``, `CHUNK` frames each)."""
CHUNK = 100
"""Frames per piece of the online trajectory (each frame re-logs only its own piece: linear cost)."""
COLORS = {"online": (80, 160, 255), "raw": (255, 160, 40), "optimized": (40, 200, 80), "ground_truth": (200, 200, 200),
          "keyframes": (255, 220, 0), "loops": (255, 60, 200)}


class ViewerError(CemslamError):
    """The Rerun SDK is missing or too old, or the viewer or the recording cannot be opened."""


def import_rerun() -> ModuleType:
    """The ``rerun`` module; `ViewerError` saying how to install it when it is missing or older than 0.46."""
    try:
        import rerun
    except ImportError:
        raise ViewerError(f"--rerun and --rrd need the Rerun SDK, which is not installed: {INSTALL_HINT}") from None
    version = tuple(int(x) for x in re.findall(r"\d+", getattr(rerun, "__version__", "0"))[:2])
    if version < MIN_RERUN:
        raise ViewerError(f"--rerun and --rrd need rerun-sdk >= 0.46, found {rerun.__version__}: {INSTALL_HINT}")
    return rerun


def open_viewer(config: ViewerConfig, spawn: bool = False, rrd: Path | str | None = None) -> RerunViewer:
    """A `RerunViewer` streaming to a spawned viewer (``spawn``: a running one on ``viewer.port`` is reused) and/or
    to the recording file ``rrd``.

    Raises:
        ViewerError: no Rerun SDK, no viewer to spawn, or ``rrd`` cannot be written.
    """
    if not spawn and rrd is None:
        raise ValueError("open_viewer: nothing to log to (spawn=False, rrd=None)")
    rr = import_rerun()
    rec = rr.RecordingStream("cemslam")
    rec.set_log_time_enabled(False)  # (the frame timeline only)
    sinks = []
    if spawn:
        try:
            rec.spawn(port=config.port, connect=False)
        except RuntimeError as e:  # e.g. no viewer executable on PATH (the message has several lines)
            raise ViewerError(f"cannot start the Rerun viewer: {str(e).strip().splitlines()[0]} ({RRD_HINT})") from None
        if not _listening(config.port):  # (e.g. no display: the viewer exits at once)
            raise ViewerError(f"the Rerun viewer did not start on port {config.port} (no display?); {RRD_HINT}")
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{config.port}/proxy"))
    if rrd is not None:
        path = Path(rrd)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "wb"):  # (fails here, in one line, rather than in the SDK's logging thread)
                pass
        except OSError as e:
            raise ViewerError(f"{path}: cannot write the recording ({e.strerror or e})") from None
        sinks.append(rr.FileSink(str(path)))
    rec.set_sinks(*sinks)
    return RerunViewer(rr, rec, config)


def _listening(port: int) -> bool:
    """Whether something accepts connections on ``port`` of this machine."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=2.0):
            return True
    except OSError:
        return False


class RerunViewer:
    """A `RunObserver` logging a run to a Rerun recording stream from a worker thread (see the module)."""

    def __init__(self, rr: ModuleType, rec: Any, config: ViewerConfig) -> None:
        """Args: rr: the ``rerun`` module; rec: its ``RecordingStream`` (sinks set); config: what to log."""
        self.rr, self.rec, self.config = rr, rec, config
        self.dropped_images = 0
        """Image frames not logged because the worker was behind (``viewer.max_pending_images``)."""
        self._seq: TumSequence | None = None
        self._gt: Trajectory | None = None
        self._frame_ids: Sequence[int] = ()
        self._last_frame = 0
        self._image_slots = threading.Semaphore(config.max_pending_images)  # image frames queued at most
        self._queue: queue.SimpleQueue[tuple[int, Callable[..., None], tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._failed = False
        self._closed = False
        # worker-thread state
        self._positions: list[np.ndarray] = []  # online estimate per frame, (3,) metres
        self._keyframes: list[np.ndarray] = []
        self._loops: list[np.ndarray] = []
        self._worker = threading.Thread(target=self._work, name="cemslam-viewer", daemon=True)
        self._worker.start()
        self._submit(0, self._log_static)

    # -- the observer (tracking thread): copy, queue, return ----------------------------------------------------

    def on_start(self, seq: TumSequence, gt: Trajectory | None, frame_ids: Sequence[int]) -> None:
        self._seq, self._gt, self._frame_ids = seq, gt, frame_ids

    def on_frame(self, frame: PreparedFrame, flow: Any, T_world_cam: np.ndarray) -> None:
        i = frame.index
        self._last_frame = i
        if i == 0:
            self._submit(0, self._log_first, frame.intrinsics.copy(), frame.gray.shape, frame.timestamp_s)
        self._submit(i, self._log_pose, np.array(T_world_cam, dtype=np.float64))
        if i % self.config.every:
            return
        if not self._image_slots.acquire(blocking=False):
            self.dropped_images += 1
            return
        flow_px = flow[0] if isinstance(flow, tuple) else flow
        mask = frame.dynamic_mask
        self._submit(i, self._log_images, i, None if frame.rgb is None else frame.rgb.copy(), frame.gray.copy(),
                     frame.depth_m.copy() if self.config.depth else None,
                     None if flow_px is None or self.config.flow == "off" else np.array(flow_px, dtype=np.float32),
                     None if mask is None else mask.copy())

    def on_keyframe(self, i: int, T_world_cam: np.ndarray) -> None:
        self._submit(i, self._log_keyframe, np.array(T_world_cam[:3, 3], dtype=np.float64))

    def on_loop(self, closure: LoopClosure, T_world_cam_i: np.ndarray, T_world_cam_j: np.ndarray) -> None:
        self._submit(max(closure.i, closure.j, self._last_frame), self._log_loop,
                     np.stack([T_world_cam_i[:3, 3], T_world_cam_j[:3, 3]]).astype(np.float64))

    def on_finish(self, raw: Trajectory, optimized: Trajectory, map_file: Path | None) -> None:
        self._submit(self._last_frame, self._log_results, raw.T_world_cam[:, :3, 3].copy(),
                     optimized.T_world_cam[:, :3, 3].copy(), map_file if self.config.map else None)

    def close(self) -> None:
        """Log what is queued, then close the viewer connection / the recording file (waits for the worker)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._worker.join()
        if self.dropped_images:
            log.info("viewer: %d image frames not logged (logging was behind tracking)", self.dropped_images)
        try:
            self.rec.flush(timeout_sec=30.0)
        except Exception as e:  # noqa: BLE001 (e.g. a viewer that went away: the run's outputs are what matters)
            log.warning("viewer: flushing the recording failed (%s)", e)
        self.rec.disconnect()

    def __enter__(self) -> RerunViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the worker thread --------------------------------------------------------------------------------------

    def _submit(self, frame: int, fn: Callable[..., None], *args: Any) -> None:
        if not self._failed and not self._closed:
            self._queue.put((frame, fn, args))

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            frame, fn, args = item
            if self._failed:
                continue
            try:
                self.rec.set_time(TIMELINE, sequence=frame)
                fn(*args)
            except Exception as e:  # noqa: BLE001 (logging stops; tracking goes on)
                self._failed = True
                log.warning("viewer: logging stopped at frame %d (%s: %s)", frame, type(e).__name__, e)

    def _log(self, what: str, archetype: Any, static: bool = False) -> None:
        self.rec.log(ENTITIES[what], archetype, static=static)

    def _log_static(self) -> None:
        rr = self.rr
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)  # the world is the first camera's frame
        self._log("dynamic_mask", rr.AnnotationContext([(1, "dynamic", (255, 40, 40))]), static=True)

    def _log_first(self, intrinsics: np.ndarray, shape: tuple[int, int], timestamp_s: float) -> None:
        """The pinhole (working resolution) and the ground truth anchored at the first frame."""
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        h, w = shape
        self._log("camera", self.rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], width=w, height=h,
                                            image_plane_distance=0.2), static=True)
        if self._gt is not None and len(self._gt):
            gt = self._gt
            k = int(np.argmin(np.abs(gt.timestamps_s - timestamp_s)))
            T_est_gt = np.linalg.inv(gt.T_world_cam[k])  # (the first frame's pose is the identity)
            self._strip("ground_truth", (T_est_gt[None] @ gt.T_world_cam)[:, :3, 3], static=True)

    def _log_pose(self, T_world_cam: np.ndarray) -> None:
        """The camera's pose; the online trajectory's current piece at image frames (and at a piece's end)."""
        rr = self.rr
        # (a quaternion: Rerun takes ~10x longer to log a 3x3 matrix)
        self._log("camera", rr.Transform3D(translation=T_world_cam[:3, 3], quaternion=R_to_quat_xyzw(T_world_cam[:3, :3])))
        self._positions.append(T_world_cam[:3, 3])
        n = len(self._positions) - 1
        if n % self.config.every == 0 or (n + 1) % CHUNK == 0:
            self._log_online(n)

    def _log_online(self, n: int) -> None:
        """The piece of the online trajectory that frame ``n`` is in, up to frame ``n``."""
        piece = self._positions[max((n // CHUNK) * CHUNK - 1, 0): n + 1]  # (joined to the previous piece's end)
        if len(piece) >= 2:
            self.rec.log(f"{ENTITIES['online']}/{n // CHUNK}",
                         self.rr.LineStrips3D([np.asarray(piece)], colors=[COLORS["online"]], radii=[0.003]))

    def _log_images(self, i: int, rgb: np.ndarray | None, gray: np.ndarray, depth_m: np.ndarray | None,
                    flow: np.ndarray | None, mask: np.ndarray | None) -> None:
        """Arrays at working resolution: rgb (h, w, 3) uint8 or None (read from the sequence), gray (h, w) uint8,
        depth_m (h, w) metres, flow (h, w, 2) pixels, mask (h, w) bool."""
        try:
            self._log_images_now(i, rgb, gray, depth_m, flow, mask)
        finally:
            self._image_slots.release()

    def _log_images_now(self, i: int, rgb: np.ndarray | None, gray: np.ndarray, depth_m: np.ndarray | None,
                        flow: np.ndarray | None, mask: np.ndarray | None) -> None:
        rr, q = self.rr, self.config.jpeg_quality
        self._image("image", rgb if rgb is not None else self._colour(i, gray), q)
        if depth_m is not None:
            mm = np.clip(np.nan_to_num(depth_m) * 1000.0 + 0.5, 0, 65535).astype(np.uint16)
            self._log("depth", rr.DepthImage(mm, meter=1000.0))
        if flow is not None and self.config.flow == "hsv":
            self._image("flow", flow_to_rgb(flow, self.config.flow_max_px), q)
        elif flow is not None:
            origins, vectors = flow_arrows(flow, self.config.arrow_stride_px)
            self._log("flow_arrows", rr.Arrows2D(origins=origins, vectors=vectors, colors=[(255, 255, 0)]))
        if mask is not None:
            self._log("dynamic_mask", rr.SegmentationImage(mask.astype(np.uint8), opacity=0.5))

    def _image(self, what: str, rgb: np.ndarray, quality: int) -> None:
        """Log (h, w, 3) uint8 RGB ``rgb`` as a JPEG (``quality`` > 0) or raw."""
        rr = self.rr
        if quality > 0:
            self._log(what, rr.EncodedImage(contents=jpeg(rgb, quality), media_type="image/jpeg"))
        else:
            self._log(what, rr.Image(rgb, color_model="RGB"))

    def _colour(self, i: int, gray: np.ndarray) -> np.ndarray:
        """Tracker frame ``i``'s colour image at the size of ``gray`` (h, w), re-read from the sequence (the grey
        image when there is no sequence or it cannot be read)."""
        import cv2

        seq = self._seq
        bgr = None if seq is None or i >= len(self._frame_ids) else cv2.imread(str(seq.rgb_path(self._frame_ids[i])))
        if seq is None or bgr is None:
            return np.repeat(gray[..., None], 3, axis=2)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if seq.undistorter is not None:  # (as the frame was tracked)
            rgb = seq.undistorter.rgb(rgb)
        h, w = gray.shape
        f = max(1, rgb.shape[1] // w)
        return rgb if rgb.shape[:2] == (h, w) else cv2.resize(rgb[: h * f, : w * f], (w, h), interpolation=cv2.INTER_AREA)

    def _log_keyframe(self, position: np.ndarray) -> None:
        self._keyframes.append(position)
        self._log("keyframes", self.rr.Points3D(np.asarray(self._keyframes), colors=[COLORS["keyframes"]], radii=[0.02]))

    def _log_loop(self, ends: np.ndarray) -> None:
        self._loops.append(ends)
        self._log("loops", self.rr.LineStrips3D(self._loops, colors=[COLORS["loops"]], radii=[0.006]))

    def _log_results(self, raw: np.ndarray, optimized: np.ndarray, map_file: Path | None) -> None:
        if self._positions:
            self._log_online(len(self._positions) - 1)
        self._strip("raw", raw)
        self._strip("optimized", optimized)
        if map_file is not None and Path(map_file).is_file():
            self._log_map(Path(map_file))

    def _strip(self, what: str, positions: np.ndarray, static: bool = False) -> None:
        """Log (N, 3) metres ``positions`` as one line strip (non-finite rows left out)."""
        p = positions[np.isfinite(positions).all(axis=1)]
        self._log(what, self.rr.LineStrips3D([p], colors=[COLORS[what]], radii=[0.004]), static=static)

    def _log_map(self, path: Path) -> None:
        """The fused map ``path`` (.ply, a mesh or a point cloud, see `cemslam.slam.map_output`)."""
        import open3d as o3d

        rr = self.rr
        mesh = o3d.io.read_triangle_mesh(str(path))
        if len(mesh.triangles):
            colors = np.asarray(mesh.vertex_colors)
            self._log("map", rr.Mesh3D(
                vertex_positions=np.asarray(mesh.vertices), triangle_indices=np.asarray(mesh.triangles),
                vertex_normals=np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None,
                vertex_colors=(colors * 255).astype(np.uint8) if len(colors) else None))
            return
        cloud = o3d.io.read_point_cloud(str(path))
        colors = np.asarray(cloud.colors)
        self._log("map", rr.Points3D(np.asarray(cloud.points), radii=[0.004],
                                     colors=(colors * 255).astype(np.uint8) if len(colors) else None))


def recording_summary(path: Path | str) -> dict[str, dict[str, Any]]:
    """What a recording (.rrd) holds, per entity path (no ``/`` in front): ``{"frames": sorted frame
    indices it was logged at, "static": whether it has static data, "components": sorted component names}``.

    Raises:
        ViewerError: no Rerun SDK.
    """
    import_rerun()
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, Any]] = {}
    for chunk in RrdReader(str(path)).stream():
        entry = out.setdefault(chunk.entity_path.lstrip("/"), {"frames": set(), "static": False, "components": set()})
        batch = chunk.to_record_batch()
        entry["components"].update(n for n in batch.schema.names if ":" in n)
        if chunk.is_static:
            entry["static"] = True
        elif TIMELINE in batch.schema.names:
            entry["frames"].update(batch.column(TIMELINE).to_pylist())
    return {k: {**v, "frames": sorted(v["frames"]), "components": sorted(v["components"])} for k, v in out.items()}
