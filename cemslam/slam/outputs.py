"""A run's output files: checked writable up front, staged in a hidden folder and moved into place together;
the partial trajectory of a run that stops early.

A failed run leaves no half-written outputs and an earlier run's files untouched. A Ctrl-C while the outputs
are moved into place waits for the moves to finish: the folder holds the complete old or the complete new set.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cemslam import __version__
from cemslam.errors import OutputError
from cemslam.evaluation.report import write_json
from cemslam.geometry.trajectory import Trajectory, write_tum
from cemslam.io.atomic import write_atomic
from cemslam.io.tum import TumSequence
from cemslam.slam.tracking_loss import gaps_report

if TYPE_CHECKING:
    from cemslam.slam.tracker import Tracker

log = logging.getLogger(__name__)

OUTPUT_FILES = {
    "trajectory_raw.tum": "chained frame-to-frame front-end motions (TUM: timestamp tx ty tz qx qy qz qw, T_world_cam)",
    "trajectory_optimized.tum": "pose-graph optimized trajectory (TUM, T_world_cam)",
    "report.json": "metrics, timing and statistics, machine-readable",
    "report.md": "this summary",
    "trajectory.png": "top view of raw, optimized and ground-truth positions",
    "config.toml": "the resolved configuration of the run",
}
"""What a complete run writes to its output folder (the report's ``files``)."""

PARTIAL_FILES = {
    "trajectory_raw.partial.tum": "chained front-end motions of the frames tracked before the run stopped",
    "trajectory_online.partial.tum": "the tracker's running estimate (keyframes, incremental pose graph) so far",
    "report.partial.json": "why and where the run stopped, gaps and skipped frames so far",
}
"""What a run that stops early (Ctrl-C, an error) leaves in ``out_dir``; a later complete run removes them."""


def staging_folder(out_dir: Path) -> Path:
    """A new hidden folder inside ``out_dir`` (created if needed) to write the outputs to first.

    Raises:
        OutputError: ``out_dir`` cannot be written (one line naming it).
    """
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=".cemslam-partial-", dir=out_dir))
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write to the output folder ({e.strerror or e}); "
                          "choose another --out") from None


def check_outputs_writable(out_dir: Path, map_path: Path | None) -> None:
    """Fail before tracking starts when ``out_dir`` (or the map's folder) cannot be written.

    Raises:
        OutputError: one line naming the folder.
    """
    os.rmdir(staging_folder(out_dir))
    if map_path is not None:
        parent = map_path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"{map_path}: cannot create the map's folder ({e.strerror or e})") from None
        if map_path.is_dir() or not os.access(parent, os.W_OK):
            raise OutputError(f"{map_path}: cannot write the map there; choose another --map path")


@contextlib.contextmanager
def staged_outputs(out_dir: Path) -> Iterator[Path]:
    """A staging folder (`staging_folder`) for the body to write to, removed afterwards in any case.

    Raises:
        OutputError: the folder cannot be made, or the body raised an `OSError` (one line naming ``out_dir``).
    """
    stage = staging_folder(out_dir)
    try:
        yield stage
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write the outputs ({e.strerror or e})") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)


@contextlib.contextmanager
def ctrl_c_deferred(message: str) -> Iterator[None]:
    """Hold a Ctrl-C (SIGINT) that arrives in the body until the body has finished, then raise it.

    The `KeyboardInterrupt` raised then carries ``partial_message = message`` (printed by the CLI). Only in the
    main thread and while SIGINT raises `KeyboardInterrupt` (Python's default handler); otherwise a plain body.
    """
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    received: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if received:
        e = KeyboardInterrupt()
        e.partial_message = message  # type: ignore[attr-defined]
        raise e


def publish(stage: Path, out_dir: Path, names: Iterable[str]) -> list[Path]:
    """Move the files ``names`` from ``stage`` into ``out_dir``; remove the `PARTIAL_FILES` an earlier run left.

    A Ctrl-C during the moves is raised once they are done (`ctrl_c_deferred`): never a mix of two runs' files.

    Returns:
        The moved files' new paths, in order.
    """
    files = []
    with ctrl_c_deferred(f"stopped after the outputs were written to {out_dir}"):
        for name in names:
            os.replace(stage / name, out_dir / name)
            files.append(out_dir / name)
        for name in PARTIAL_FILES:  # left by an earlier run that stopped early
            (out_dir / name).unlink(missing_ok=True)
    return files


def save_partial(out_dir: Path, seq: TumSequence, tracker: Tracker, frame_ids: Sequence[int],
                 error: BaseException) -> None:
    """Save the trajectory tracked so far under `PARTIAL_FILES` names; note where on ``error``.

    ``frame_ids``: the sequence position of each tracked frame. Sets ``error.partial_message`` (printed by
    the CLI) and adds it as a note (shown in tracebacks). Never raises: a failure here is logged and the
    original error goes on. Once the online estimates are freed (`Tracker.release_graph`, after the final
    optimisation) only the raw trajectory and the report are saved.
    """
    k = min(len(tracker.timestamps_s), len(tracker.T_world_cam_raw), len(frame_ids))
    online = len(tracker.T_world_cam_est) >= k
    reason = "interrupted (Ctrl-C)" if isinstance(error, KeyboardInterrupt) else f"{type(error).__name__}: {error}"
    try:
        saved: list[Path] = []
        if k > 0:
            ts = np.asarray(tracker.timestamps_s[:k])
            head = f"cemslam PARTIAL run, stopped after {k} of {len(seq)} frames: {reason}"
            trajectories = [("trajectory_raw.partial.tum", tracker.T_world_cam_raw)]
            if online:
                trajectories.append(("trajectory_online.partial.tum", tracker.T_world_cam_est))
            for name, T_world_cam in trajectories:
                tr = Trajectory(ts, np.stack(T_world_cam[:k]))
                saved.append(write_atomic(out_dir / name,
                                          lambda p, tr=tr: write_tum(p, tr, header=f"{head}\nT_world_cam")))
        info = {
            "cemslam_version": __version__, "sequence": str(seq.root), "reason": reason,
            "frames_tracked": k, "n_frames_in_sequence": len(seq),
            "last_frame": frame_ids[k - 1] if k else None,
            "last_timestamp_s": float(tracker.timestamps_s[k - 1]) if k else None,
            "tracking_gaps": gaps_report(tracker.gaps, tracker.timestamps_s, frame_ids,
                                         tracker.config.tracking_loss.bridge),
            "skipped_frames": list(seq.skipped),
            "files": {name: PARTIAL_FILES[name] for name in PARTIAL_FILES
                      if name.endswith(".json") or (k and (online or "online" not in name))},
        }
        saved.append(write_atomic(out_dir / "report.partial.json", lambda p: write_json(p, info)))
    except Exception as e:  # noqa: BLE001 (never hide the error that stopped the run)
        log.error("could not save the partial trajectory in %s: %s", out_dir, e)
        return
    where = f"frame {frame_ids[k - 1]}" if k else "the start"
    msg = (f"stopped at {where} ({k} of {len(seq)} frames tracked); partial trajectory saved to {saved[0]}"
           if k else f"stopped before any frame was tracked; see {saved[0]}")
    error.partial_message = msg  # type: ignore[attr-defined]
    error.add_note(f"cemslam: {msg}")
    log.info("%s", msg)


@contextlib.contextmanager
def partial_on_error(out_dir: Path, seq: TumSequence, tracker: Tracker, frame_ids: Sequence[int],
                     catch: type[BaseException] = BaseException) -> Iterator[None]:
    """On an exception of type ``catch`` in the body (any, Ctrl-C included, by default): `save_partial`, then let
    the exception go on. One that already says where the run stopped (``partial_message``) is left as it is."""
    try:
        yield
    except catch as e:  # Ctrl-C or an error: keep what was tracked, then stop
        if getattr(e, "partial_message", None) is None:
            save_partial(out_dir, seq, tracker, frame_ids, e)
        raise
