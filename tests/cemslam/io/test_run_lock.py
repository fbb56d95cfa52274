"""The output folder's lock: taken, refused to a second taker, stale locks taken over, released on errors."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cemslam.errors import OutputError, OutputLockedError
from cemslam.io.run_lock import LOCK_NAME, UNREADABLE_STALE_S, acquire, output_lock, release


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_lock_holds_pid_and_host_and_is_removed(tmp_path: Path) -> None:
    out = tmp_path / "out"  # created by the lock
    with output_lock(out) as path:
        assert path == out / LOCK_NAME
        assert path.read_text().split() == [str(os.getpid()), socket.gethostname()]
    assert list(out.iterdir()) == []


def test_second_lock_is_refused_naming_folder_and_pid(tmp_path: Path) -> None:
    with output_lock(tmp_path):
        with pytest.raises(OutputLockedError, match=rf"{tmp_path}: another cemslam run \(process {os.getpid()} ") as e:
            acquire(tmp_path)
        assert "\n" not in str(e.value) and isinstance(e.value, OutputError)
        assert (tmp_path / LOCK_NAME).is_file()  # the refused run leaves the holder's lock alone
    assert not (tmp_path / LOCK_NAME).exists()


def test_stale_lock_is_taken_over(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    pid = _dead_pid()
    (tmp_path / LOCK_NAME).write_text(f"{pid} {socket.gethostname()}\n")
    with caplog.at_level(logging.INFO, logger="cemslam.io.run_lock"), output_lock(tmp_path) as path:
        assert path.read_text().split()[0] == str(os.getpid())
    assert [r.getMessage() for r in caplog.records] == [
        f"{tmp_path}: taking over the lock of process {pid} on {socket.gethostname()}, which no longer runs"]
    assert list(tmp_path.iterdir()) == []


def test_lock_of_another_host_holds(tmp_path: Path) -> None:
    (tmp_path / LOCK_NAME).write_text(f"{_dead_pid()} some-other-host\n")
    with pytest.raises(OutputLockedError, match="on some-other-host"):
        acquire(tmp_path)


def test_unreadable_lock_is_stale_only_when_old(tmp_path: Path) -> None:
    path = tmp_path / LOCK_NAME
    path.write_text("")
    with pytest.raises(OutputLockedError, match="another process"):
        acquire(tmp_path)
    old = time.time() - 2 * UNREADABLE_STALE_S
    os.utime(path, (old, old))
    release(acquire(tmp_path))
    assert not path.exists()


def test_released_on_exception(tmp_path: Path) -> None:
    with pytest.raises(KeyboardInterrupt), output_lock(tmp_path):
        raise KeyboardInterrupt
    assert not (tmp_path / LOCK_NAME).exists()
    with pytest.raises(ValueError, match="boom"), output_lock(tmp_path):
        raise ValueError("boom")
    assert not (tmp_path / LOCK_NAME).exists()


def test_release_leaves_another_process_lock(tmp_path: Path) -> None:
    path = tmp_path / LOCK_NAME
    path.write_text(f"{os.getppid()} {socket.gethostname()}\n")
    release(path)
    assert path.is_file()


def test_unwritable_folder_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="cannot write to the output folder"):
        acquire(tmp_path / "file" / "out")
