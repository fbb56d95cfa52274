"""The keyframe model in a worker process, so that its alignment and fusion overlap the tracking of the next frames.

Open3D's voxel-block grid holds Python's interpreter lock while it integrates and ray-casts, so a thread cannot
overlap it with tracking; a process can. `ModelProcess` runs a `cemslam.backend.model_tracking.KeyframeModel` in a
spawned process (Open3D is imported there, not in the tracking process) and forwards ``align``, ``integrate`` and
a size report to it. Requests are served in the order they are sent and every request gets one reply, read in the
same order, so the model sees exactly the sequence of operations the caller issued. Requests are written to the pipe
by a sender thread: a keyframe's depth is larger than the pipe's buffer, and writing it from the tracking thread would
block it until the worker has finished its previous request and reads again.
"""

from __future__ import annotations

import multiprocessing
import queue
import signal
import sys
import threading
import types
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from cemslam.backend.model_tracking import ModelAlignment, ModelTrackingConfig
from cemslam.errors import CemslamError

__all__ = ["ModelProcess"]


class ModelProcess:
    """A `KeyframeModel` in a worker process. ``send_*`` queue a request; `receive` reads the oldest reply.

    ``threads``: Open3D's threads in the worker (0: its default, one per core). On two cores a second one takes the
    tracking thread's core while it integrates (``runtime.model_threads``).
    """

    def __init__(self, config: ModelTrackingConfig, threads: int = 0) -> None:
        ctx = multiprocessing.get_context("spawn")  # (a fork would copy the tracker's threads and locks)
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, config, int(threads)), name="keyframe-model", daemon=True)
        self._proc.start()
        child.close()
        self._due: list[str] = []  # the requests whose replies have not been read, oldest first
        self._used = False  # whether any request was sent
        self._outbox: queue.SimpleQueue[tuple[str, tuple[Any, ...]] | None] = queue.SimpleQueue()
        self._send_error: BaseException | None = None
        self._sender = threading.Thread(target=self._pump, name="keyframe-model-sender", daemon=True)
        self._sender.start()

    @property
    def used(self) -> bool:
        """Whether any request was sent (a run too short to need the model sends none)."""
        return self._used

    def _pump(self) -> None:
        """The sender thread: write the queued requests to the pipe, in order, until None."""
        while (item := self._outbox.get()) is not None:
            try:
                self._conn.send(item)
            except (BrokenPipeError, OSError) as e:  # the worker is gone: `receive` says so
                self._send_error = e
                return

    def send_align(self, depth_m: np.ndarray, intrinsics: np.ndarray, T_world_cam_pred: np.ndarray) -> None:
        """Queue `KeyframeModel.align` (arguments as there); its reply is ``(ModelAlignment or None, last_reject)``."""
        self._send("align", depth_m, intrinsics, T_world_cam_pred)

    def send_integrate(self, depth_m: np.ndarray, intrinsics: np.ndarray, T_world_cam: np.ndarray) -> None:
        """Queue `KeyframeModel.integrate` (arguments as there); its reply is None."""
        self._send("integrate", depth_m, intrinsics, T_world_cam)

    def send_report(self) -> None:
        """Queue a size report; its reply is ``{"n_integrated", "n_blocks", "n_restarts", "block_bytes", "threads"}``
        (``threads``: Open3D's thread limit in the worker)."""
        self._send("report")

    def _send(self, name: str, *args: Any) -> None:
        self._outbox.put((name, args))
        self._due.append(name)
        self._used = True

    def receive(self, name: str) -> Any:
        """The reply to the oldest unread request, which must be a ``name`` request (earlier replies of other kinds
        are read and dropped first).

        Raises:
            CemslamError: the worker failed (its error message) or is gone.
        """
        while self._due:
            kind = self._due.pop(0)
            try:
                ok, value = self._conn.recv()
            except EOFError:
                detail = f" ({self._send_error})" if self._send_error is not None else ""
                raise CemslamError(f"the keyframe model's worker process stopped unexpectedly{detail}") from None
            if not ok:
                raise CemslamError(f"keyframe model: {value}")
            if kind == name:
                return value
        raise ValueError(f"no {name} request is waiting for its reply")

    def close(self) -> None:
        """Stop the worker (its model is lost)."""
        if self._proc.is_alive():
            if not self._used:  # (a run too short to need it: no wait for its imports)
                self._proc.terminate()
            else:
                self._outbox.put(("stop", ()))
        self._outbox.put(None)
        self._sender.join(timeout=10)
        if self._proc.is_alive() and self._used:
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.terminate()
        self._proc.join(timeout=10)
        self._conn.close()


_PLOTLY_DRAWING = "open3d.visualization.draw_plotly"


def _without_plotly_drawing() -> None:
    """Keep ``import open3d`` from importing Plotly and Dash in this process, which never draws.

    The package's ``__init__`` imports ``open3d.visualization.draw_plotly``, a module that plots with Plotly and
    serves with Dash: 0.35 s of the worker's ~0.85 s Open3D import on two cores, at the start of every run. A
    placeholder module stands in for it; its functions raise if anything calls them.
    """
    if _PLOTLY_DRAWING in sys.modules:
        return
    stub = types.ModuleType(_PLOTLY_DRAWING, "Placeholder: Plotly drawing is not available in the keyframe-model worker.")

    def missing(name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)

        def unavailable(*args: Any, **kwargs: Any) -> Any:
            raise RuntimeError(f"{_PLOTLY_DRAWING}.{name} is not available in the keyframe-model worker")
        return unavailable

    stub.__getattr__ = missing  # type: ignore[method-assign]  (PEP 562: `from ... import name` asks it)
    sys.modules[_PLOTLY_DRAWING] = stub


def _serve(conn: Connection, config: ModelTrackingConfig, threads: int = 0) -> None:
    """The worker: one `KeyframeModel` (on ``threads`` Open3D threads; 0: Open3D's default), requests served in
    order until ``stop``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the tracking process's to handle
    _without_plotly_drawing()
    from cemslam.backend.model_tracking import KeyframeModel

    model = KeyframeModel(config)
    if threads > 0:
        model.set_threads(threads)
    while True:
        try:
            name, args = conn.recv()
        except EOFError:
            return
        if name == "stop":
            return
        try:
            value: Any = None
            if name == "align":
                res: ModelAlignment | None = model.align(*args)
                value = (res, model.last_reject)
            elif name == "integrate":
                model.integrate(*args)
            elif name == "report":
                value = {"n_integrated": model.n_integrated, "n_blocks": model.n_blocks,
                         "n_restarts": model.n_restarts, "block_bytes": model.block_bytes,
                         "threads": model.threads}
            else:
                raise ValueError(f"unknown request {name!r}")
            conn.send((True, value))
        except Exception as e:  # noqa: BLE001 (sent back: the tracking process raises it)
            conn.send((False, f"{type(e).__name__}: {e}"))
