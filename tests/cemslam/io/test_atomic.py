"""Tests of `cemslam.io.atomic`: complete files or none."""

from __future__ import annotations

from pathlib import Path

import pytest

from cemslam.io.atomic import write_atomic, write_text_atomic


def test_write_text_atomic_creates_folder_and_replaces(tmp_path: Path) -> None:
    p = tmp_path / "a" / "b.txt"
    write_text_atomic(p, "one")
    write_text_atomic(p, "two")
    assert p.read_text() == "two"
    assert sorted(x.name for x in p.parent.iterdir()) == ["b.txt"]


def test_failed_write_keeps_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    p = tmp_path / "b.txt"
    p.write_text("old")

    def fail(tmp: Path) -> None:
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomic(p, fail)
    assert p.read_text() == "old"
    assert [x.name for x in tmp_path.iterdir()] == ["b.txt"]


def test_suffix_reaches_the_writer(tmp_path: Path) -> None:
    seen: list[str] = []
    write_atomic(tmp_path / "m.ply", lambda tmp: (seen.append(tmp.name), tmp.write_bytes(b"x")), suffix=".ply")
    assert seen[0].endswith(".ply") and (tmp_path / "m.ply").read_bytes() == b"x"


def test_file_gets_the_usual_permissions(tmp_path: Path) -> None:
    """Like ``open(path, "w")``: 0o666 less the umask (a temporary file from mkstemp alone would be 0o600)."""
    import os

    old = os.umask(0o027)
    try:
        p = write_text_atomic(tmp_path / "c.txt", "x")
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o640
