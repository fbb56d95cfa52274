"""One run per output folder: `cemslam run` on a folder another process holds exits 1 with one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HOLD = """
import sys
from cemslam.io.run_lock import output_lock
with output_lock(sys.argv[1]):
    print("held", flush=True)
    sys.stdin.read()
"""


def test_second_run_on_a_locked_folder_exits_1_with_one_line(tmp_path: Path, sample_dir: Path) -> None:
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        res = subprocess.run([sys.executable, "-m", "cemslam.cli", "run", str(sample_dir), "--out", str(out),
                              "--max-frames", "3", "-q"], capture_output=True, text=True, timeout=300,
                             env={**os.environ, "PYTHONWARNINGS": "ignore"})
        assert res.returncode == 1, res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1, res.stderr
        assert lines[0].startswith(f"cemslam: error: {out}: another cemslam run (process {holder.pid} ")
        assert not (out / "report.json").exists()
        assert (out / ".cemslam.lock").is_file()  # still the holder's
    finally:
        holder.communicate("", timeout=60)
    assert holder.returncode == 0
    assert list(out.iterdir()) == []  # the holder released it
