"""`release_free_memory`: the heap's free pages go back to the operating system (glibc), nothing in use moves."""

from __future__ import annotations

import platform
import sys
from pathlib import Path

import pytest

from cemslam import memory

_GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


def _rss_mb() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096 / 2**20


@pytest.mark.skipif(not _GLIBC, reason="malloc_trim is glibc's")
def test_free_pages_between_blocks_in_use_go_back() -> None:
    assert memory._malloc_trim is not None
    blocks = [bytes([k % 251]) * (64 << 10) for k in range(800)]  # 50 MiB of 64 KiB heap blocks (below mmap's)
    del blocks[::2]  # 25 MiB of holes between blocks still in use: the heap cannot shrink from its top
    before = _rss_mb()
    assert memory.release_free_memory() in (True, False)
    after = _rss_mb()
    assert before - after > 10.0, f"RSS {before:.1f} -> {after:.1f} MiB"
    assert all(b == bytes([(2 * k + 1) % 251]) * (64 << 10) for k, b in enumerate(blocks))  # (untouched)


def test_without_malloc_trim_nothing_happens(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(memory, "_malloc_trim", None)
    assert memory.release_free_memory() is False
