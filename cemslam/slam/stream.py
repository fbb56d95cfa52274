"""The frame stream: read, prepare and compute the flow of frames ahead of the tracker (prefetch threads)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator, MutableSequence
from typing import Any, TypeVar

import numpy as np

from cemslam.frontend.flow_sources import make_flow
from cemslam.frontend.frames import PreparedFrame
from cemslam.io.tum import TumSequence
from cemslam.slam.depth import DepthFn, frame_depth
from cemslam.slam.frontends import FrontEnd

_END = object()
_T = TypeVar("_T")

READ_THREAD = "cemslam-prefetch"
"""The name of the thread that reads and prepares frames (and computes their flow without ``flow_thread``)."""
FLOW_THREAD = "cemslam-flow"
"""The name of the thread that computes the flow with ``flow_thread``."""


def prepared_stream(
    seq: TumSequence, odometry: FrontEnd, intrinsics: np.ndarray, prefetch: int,
    depth_fn: DepthFn | None = None, frame_ids: MutableSequence[int] | None = None, colour_factor: int = 1,
    flow_thread: bool = False,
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
            ``prefetch`` frames ahead (OpenCV and torch release the interpreter lock, so this uses a second core
            while the main thread solves). Errors in the workers (e.g. an unreadable image) are re-raised here, in
            order.
        flow_thread: with ``prefetch > 0``, the flow is computed in a second worker thread, one frame behind the
            reading one: reading and a slow flow (a network) overlap instead of adding up. The same frames and flows
            either way.

    The flow is (h, w, 2) pixels at working resolution (from ``cemnet2``: ``(flow, dynamic mask (h, w) bool)``).
    """
    flow = make_flow(odometry.config) if odometry.uses_flow else None

    def read() -> Iterator[PreparedFrame]:
        for k, frame in enumerate(seq.frames(colour_factor=colour_factor)):
            cur = odometry.prepare(frame.rgb, frame_depth(frame, depth_fn), intrinsics, k, frame.timestamp_s,
                                   frame.depth_timestamp_s)
            if frame_ids is not None:
                frame_ids.append(frame.index)
            yield cur

    def with_flow(frames: Iterator[PreparedFrame]) -> Iterator[tuple[PreparedFrame, np.ndarray | None]]:
        prev: PreparedFrame | None = None
        try:
            for cur in frames:
                yield cur, (flow(prev, cur) if prev is not None and flow is not None else None)
                prev = cur
        finally:  # (stops the reading thread now, also when the flow fails: the error keeps this frame alive)
            _close(frames)

    if prefetch <= 0:
        yield from with_flow(read())
    elif flow_thread and flow is not None:  # (one prepared frame waits for the flow thread: a frame is ~3 MB at 320x240)
        yield from _in_thread(lambda: with_flow(_in_thread(read, 1, READ_THREAD)), max(1, prefetch - 1), FLOW_THREAD)
    else:
        yield from _in_thread(lambda: with_flow(read()), prefetch, READ_THREAD)


def _close(items: Iterator[Any]) -> None:
    """Close the iterator ``items`` if it can be closed (a generator: its ``finally`` clauses run now)."""
    close = getattr(items, "close", None)
    if close is not None:
        close()


def _in_thread(make: Callable[[], Iterator[_T]], maxsize: int, name: str) -> Iterator[_T]:
    """The items of the iterator ``make()``, produced by a worker thread ``name`` up to ``maxsize`` ahead.

    An error in the worker is raised here after the items before it. Closing this generator stops the worker (and
    closes its iterator, which stops any worker that one reads from) before it returns.
    """
    q: queue.Queue[Any] = queue.Queue(maxsize=maxsize)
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
        items = make()
        try:
            for item in items:
                if not put(item):
                    return
            put(_END)
        except BaseException as e:  # noqa: BLE001 (handed to the consumer, which re-raises it)
            put(e)
        finally:
            _close(items)

    worker = threading.Thread(target=work, name=name, daemon=True)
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
