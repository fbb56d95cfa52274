"""What machine a measurement ran on: CPU, cores, memory, load, library versions (`machine_info`), and how fast
its cores are at that moment (`core_speed`), so that timings from different days can be compared."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

__all__ = ["core_speed", "machine_info"]


def machine_info() -> dict[str, Any]:
    """CPU model, core count, load, OS and library versions of this machine."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions: dict[str, str] = {"python": platform.python_version()}
    from importlib import metadata

    for mod, dist in (("numpy", "numpy"), ("torch", "torch"), ("open3d", "open3d"), ("gtsam", "gtsam"),
                      ("cv2", "opencv-python")):
        try:
            versions[mod] = str(getattr(__import__(mod), "__version__", None) or metadata.version(dist))
        except Exception:  # noqa: BLE001 (a missing or broken library is reported, not fatal)
            versions[mod] = "n/a"
    try:
        load = list(os.getloadavg())
    except OSError:
        load = []
    mem_gb = float("nan")
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = int(line.split()[1]) / 1024**2
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gb": mem_gb, "load_average_1_5_15": load,
            "os": platform.platform(), "versions": versions}


_CORE_PROBE = (
    "import time\n"
    "t = time.perf_counter()\n"
    "x = 0\n"
    "for i in range(1_000_000):\n"
    "    x += i * i\n"
    "print(time.perf_counter() - t)\n"
)
"""A fixed pure-Python loop, timed inside its own interpreter: how fast a core is right now (a virtual machine's
host gives it more or less; readings with each bench in benchmarks/RESULTS.md)."""


def core_speed() -> dict[str, Any]:
    """How fast the cores are now: the seconds of `_CORE_PROBE` alone, then on every core at once.

    The load average does not show a virtual machine's host taking time from it; this does. A run that keeps every
    core busy slows down with the slowest core, so ``all_cores_s`` (one time per core, run together) is the one to
    compare between benches. Takes well under a second (two interpreter starts and two probes).
    """
    def probe(n: int) -> list[float]:
        procs = [subprocess.Popen([sys.executable, "-c", _CORE_PROBE], stdout=subprocess.PIPE, text=True)
                 for _ in range(n)]
        return sorted(float(p.communicate(timeout=60)[0]) for p in procs)

    try:
        return {"one_core_s": probe(1)[0], "all_cores_s": probe(os.cpu_count() or 1)}
    except (OSError, ValueError, subprocess.SubprocessError):  # (a probe that cannot run is left out, not fatal)
        return {}
