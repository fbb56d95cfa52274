"""Handing freed heap memory back to the operating system between the phases of a run (`release_free_memory`).

A long run frees a lot once tracking ends (the loop detector's keyframes, the recent frames, the incremental
solver), but glibc's allocator keeps freed blocks inside its heap, resident, and the final optimisation, the
evaluation and the outputs then mostly land in fresh pages above them. ``malloc_trim`` gives the free pages back,
so those phases reuse them instead of adding to the run's peak. Elsewhere (no glibc) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

__all__ = ["release_free_memory"]


def _load_malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        fn = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_malloc_trim = _load_malloc_trim()


def release_free_memory() -> bool:
    """Return the heap's free pages to the operating system (glibc ``malloc_trim(0)``; 1-2 ms at the end of a
    10,000-frame run). Nothing is moved or freed that is in use. Returns whether anything was released."""
    if _malloc_trim is None:
        return False
    t0 = time.perf_counter()
    released = bool(_malloc_trim(0))
    log.debug("malloc_trim: %s in %.1f ms", "released memory" if released else "nothing to release",
              1e3 * (time.perf_counter() - t0))
    return released
