"""Reading the text files of a sequence folder, with one-line errors that name the file."""

from __future__ import annotations

from pathlib import Path

from cemslam.errors import DatasetError


def read_text(path: Path, error: type[DatasetError] = DatasetError) -> str:
    """The text of ``path``; ``error`` (one line naming the file) when it cannot be read or decoded."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not a text file (byte {e.start} is not UTF-8); is this the right file?") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({e.strerror or e})") from None


def shorten(line: str, n: int = 60) -> str:
    """``line`` quoted, cut to ``n`` characters (with ``...``) for an error message."""
    return repr(line if len(line) <= n else line[:n] + "...")
