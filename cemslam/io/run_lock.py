"""One run per output folder: a lock file ``OUT/.cemslam.lock`` holding the PID and host of the run writing there.

The file is created with ``O_CREAT | O_EXCL`` (so exactly one of two runs starting together gets it) and
removed when the run ends, normally or by an error. A lock whose process no longer exists on this host (a
run that was killed) is stale and taken over. A lock of another host cannot be checked: it holds until the
file is removed by hand.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from cemslam.errors import OutputError, OutputLockedError

log = logging.getLogger(__name__)

LOCK_NAME = ".cemslam.lock"
"""Name of the lock file inside the output folder."""
UNREADABLE_STALE_S = 10.0
"""A lock file that holds no ``PID host`` line (its writer died between creating and writing it) is stale
when it is older than this, seconds."""


def _owner(path: Path) -> tuple[int, str] | None:
    """``(pid, host)`` written in the lock file ``path``, or None when it cannot be read or parsed."""
    try:
        parts = path.read_text(encoding="utf-8").split()
        return int(parts[0]), parts[1]
    except (OSError, ValueError, IndexError, UnicodeDecodeError):
        return None


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by another user
        return True
    return True


def _is_stale(path: Path, owner: tuple[int, str] | None) -> bool:
    """Whether the lock ``path`` (held by ``owner``) was left by a run that no longer exists."""
    if owner is None:
        try:
            return time.time() - path.stat().st_mtime > UNREADABLE_STALE_S
        except FileNotFoundError:
            return True
    pid, host = owner
    return host == socket.gethostname() and not _alive(pid)


def _create(path: Path) -> bool:
    """Create the lock file ``path`` with this process's ``PID host``; False when it exists already."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    except OSError as e:
        raise OutputError(f"{path.parent}: cannot create the lock file {path.name} ({e.strerror or e}); "
                          "choose another --out") from None
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(f"{os.getpid()} {socket.gethostname()}\n")
    return True


def _take_over(path: Path, owner: tuple[int, str] | None) -> None:
    """Remove the stale lock ``path`` of ``owner``, unless another run replaced it meanwhile."""
    aside = path.with_name(f"{LOCK_NAME}.stale-{os.getpid()}")
    try:
        os.replace(path, aside)
    except FileNotFoundError:  # another run removed it first
        return
    if _owner(aside) != owner:  # another run took it over and holds it now: put it back
        with contextlib.suppress(OSError):
            os.link(aside, path)
    else:
        who = f"process {owner[0]} on {owner[1]}" if owner else "an unknown process"
        log.info("%s: taking over the lock of %s, which no longer runs", path.parent, who)
    aside.unlink(missing_ok=True)


def acquire(out_dir: Path) -> Path:
    """Take the lock of ``out_dir`` (created if needed).

    Returns:
        The lock file's path (pass it to `release`).

    Raises:
        OutputLockedError: another live run holds it (the message names the folder and that run's PID).
        OutputError: the lock file cannot be created.
    """
    path = Path(out_dir) / LOCK_NAME
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write to the output folder ({e.strerror or e}); "
                          "choose another --out") from None
    for _ in range(3):  # (a stale lock taken over, then maybe lost to a run starting at the same time)
        if _create(path):
            return path
        owner = _owner(path)
        if not _is_stale(path, owner):
            who = f"process {owner[0]} on {owner[1]}" if owner else "another process"
            raise OutputLockedError(
                f"{out_dir}: another cemslam run ({who}) is writing to this folder; wait for it, choose another "
                f"--out, or remove {path} if no such run is left")
        _take_over(path, owner)
    raise OutputLockedError(f"{out_dir}: cannot take the folder's lock {path} (other runs keep taking it)")


def release(path: Path) -> None:
    """Remove the lock file ``path`` if this process holds it."""
    owner = _owner(path)
    if owner is not None and owner[0] == os.getpid():
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def output_lock(out_dir: Path | str) -> Iterator[Path]:
    """Hold the lock of ``out_dir`` (`acquire`) for the body; released afterwards in any case.

    Raises:
        OutputLockedError / OutputError: see `acquire`.
    """
    path = acquire(Path(out_dir))
    try:
        yield path
    finally:
        release(path)
