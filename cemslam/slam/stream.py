"""The frame stream: read, prepare and compute the flow of frames ahead of the tracker (a prefetch thread)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator, MutableSequence
from typing import Any

import numpy as np

from cemslam.frontend.odometry import PreparedFrame, make_flow
from cemslam.io.tum import TumSequence
from cemslam.slam.depth import DepthFn, frame_depth
from cemslam.slam.frontends import FrontEnd

_END = object()


def prepared_stream(
    seq: TumSequence, odometry: FrontEnd, intrinsics: np.ndarray, prefetch: int,
    depth_fn: DepthFn | None = None, frame_ids: MutableSequence[int] | None = None, colour_factor: int = 1,
) -> Iterator[tuple[PreparedFrame, np.ndarray | None]]:
    """Yield ``(prepared frame, flow from the previous frame or None)`` for every usable frame of ``seq``.

    Bad frames are skipped as `TumSequence.frames` decides (``dataset.skip_bad_frames``); the prepared
    frames are numbered 0, 1, 2, ... without gaps (what `Tracker` expects), and ``frame_ids`` (if given)
    receives the sequence position of each, in order.

    Args:
        intrinsics: (4,) ``fx, fy, cx, cy`` pixels at full resolution.
        depth_fn: maps a frame's (H, W, 3) uint8 RGB to (H, W) float32 metres; it supplies the depth of
            frames read without depth (``dataset.rgb_only``).
        colour_factor: colour images are read this much smaller where the format allows (`TumSequence.frames`);
            the front end's working-size factor (`cemslam.slam.frontends.colour_factor`), or 1.
        prefetch: with ``prefetch > 0`` a worker thread reads, prepares and computes the flow of up to
            ``prefetch`` frames ahead (OpenCV releases the GIL, so this uses a second core while the main
            thread solves). Errors in the worker (e.g. an unreadable image) are re-raised here, in order.

    The flow is (h, w, 2) pixels at working resolution (from ``cemnet2``: ``(flow, dynamic mask (h, w) bool)``).
    """
    flow = make_flow(odometry.config) if odometry.uses_flow else None

    def produce() -> Iterator[tuple[PreparedFrame, np.ndarray | None]]:
        prev: PreparedFrame | None = None
        for k, frame in enumerate(seq.frames(colour_factor=colour_factor)):
            cur = odometry.prepare(frame.rgb, frame_depth(frame, depth_fn), intrinsics, k, frame.timestamp_s)
            if frame_ids is not None:
                frame_ids.append(frame.index)
            yield cur, (flow(prev, cur) if prev is not None and flow is not None else None)
            prev = cur

    if prefetch <= 0:
        yield from produce()
        return
    q: queue.Queue[Any] = queue.Queue(maxsize=prefetch)
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in produce():
                if not put(item):
                    return
            put(_END)
        except BaseException as e:  # noqa: BLE001 (handed to the consumer, which re-raises it)
            put(e)

    worker = threading.Thread(target=work, name="cemslam-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        worker.join(timeout=5.0)
