"""TUM ``timestamp filename`` lists (``rgb.txt``, ``depth.txt``) and the compact file list a sequence keeps."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from cemslam.errors import DatasetError
from cemslam.io.text import read_text as _read_text
from cemslam.io.text import shorten as _shorten

__all__ = ["FileList", "numbered_files", "read_list_file"]


def read_list_file(path: Path) -> tuple[np.ndarray, list[str]]:
    """Read a TUM ``timestamp filename`` list.

    Timestamps must be finite and strictly increasing (the order frames are tracked in); blank lines and
    ``#`` comments are skipped; fields may be separated by spaces, tabs or commas.

    Returns:
        ``(timestamps_s (N,), filenames)``.

    Raises:
        DatasetError: the file is missing, unreadable or empty; a line is malformed (the message names the
            file and the 1-based line); a timestamp repeats or goes backwards.
    """
    if not path.is_file():
        raise DatasetError(f"{path}: file not found (a TUM folder needs rgb.txt and depth.txt, "
                           "one 'timestamp filename' per line)")
    stamps: list[float] = []
    names: list[str] = []
    line_of: list[int] = []
    for lineno, line in enumerate(_read_text(path).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < 2:
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename', got {_shorten(line)}")
        try:
            t = float(parts[0])
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: bad timestamp {_shorten(parts[0], 30)} "
                               "(expected seconds, e.g. 1305031102.175304)") from None
        if not np.isfinite(t):
            raise DatasetError(f"{path}:{lineno}: timestamp {parts[0]!r} is not a finite number")
        if stamps and t == stamps[-1]:
            raise DatasetError(f"{path}:{lineno}: timestamp {parts[0]} repeats line {line_of[-1]}; "
                               "each timestamp must appear once (remove the duplicate line)")
        if stamps and t < stamps[-1]:
            raise DatasetError(f"{path}:{lineno}: timestamp {parts[0]} is earlier than {stamps[-1]:.6f} on line "
                               f"{line_of[-1]}; the list must be sorted by time (e.g. sort -n)")
        stamps.append(t)
        names.append(parts[1])
        line_of.append(lineno)
    if not stamps:
        raise DatasetError(f"{path}: no entries (the file is empty or holds only comments); "
                           "expected one 'timestamp filename' per line")
    return np.asarray(stamps, dtype=np.float64), names


class FileList:
    """File paths under one folder, kept as one fixed-width byte array (~50 B per file instead of a `Path` object
    and its strings, ~700 B): on 10,000-frame sequences the two per-frame lists were 7 MB of the peak memory.
    Indexing makes the `Path`."""

    def __init__(self, root: Path, names: list[str]) -> None:
        self.root = root
        self._root = str(root)
        self._names = np.array([n.encode("utf-8", "surrogateescape") for n in names], dtype=np.bytes_)

    def __len__(self) -> int:
        return int(self._names.size)

    def __getitem__(self, i: int) -> Path:
        return Path(self.file(i))

    def file(self, i: int) -> str:
        """File ``i`` as a string (reading every frame through a `Path` would intern its parts in Python's table of
        interned strings: ~2 MB more memory on a 10,000-frame run)."""
        return os.path.join(self._root, bytes(self._names[i]).decode("utf-8", "surrogateescape"))


def numbered_files(folder: Path, pattern: re.Pattern[str], prefix: str = "") -> list[tuple[int, str]]:
    """``(number, prefix + name)`` of the files in ``folder`` whose name matches ``pattern`` (its first group: the
    frame number), by number; empty when ``folder`` is not a directory. For layouts that name frames by number
    instead of listing them (7-Scenes, ScanNet, Replica)."""
    found = []
    for p in folder.iterdir() if folder.is_dir() else ():
        m = pattern.match(p.name)
        if m:
            found.append((int(m.group(1)), prefix + p.name))
    return sorted(found)
