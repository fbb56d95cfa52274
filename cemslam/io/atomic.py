"""Atomic file output: write to a temporary file beside the target, then rename it into place.

A reader (or a crash) never sees a half-written file: the target either keeps its old content or gets the
complete new one (``os.replace`` is atomic within one file system).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def write_atomic(path: Path | str, write: Callable[[Path], object], suffix: str = "") -> Path:
    """Create ``path`` by calling ``write(tmp)`` on a temporary path in the same folder, then renaming it.

    Args:
        path: the file to create or replace (its folder is created if needed).
        write: writes the whole file to the path it is given; its return value is ignored.
        suffix: ending of the temporary file's name, for writers that pick the format from it (``".ply"``).

    Returns:
        ``path``.

    Raises:
        OSError: the folder or the file cannot be written (the temporary file is removed).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it owner-only; the file gets the usual permissions
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _umask() -> int:
    """The process's file-creation mask (read by setting it and restoring it at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_text_atomic(path: Path | str, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; see `write_atomic`."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
