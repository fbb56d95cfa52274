"""A real Ctrl-C (SIGINT) to ``cemslam run`` at several points after start-up is never lost and leaves no mess.

Each case starts ``cemslam run`` in a child process through a launcher that wraps one function of the run (a
step of `run_sequence`, the back end's optimisation, an output writer): on its chosen call the wrapper prints a
marker line and waits inside the function until the test has sent one real SIGINT (then half a second more,
so a held signal has its chance to be lost). The test then checks:
exit code 130, one ``cemslam: interrupted`` line on stderr and no traceback, no staging folder, temporary file
or lock file left behind, and what the output folder holds:

* stopped before the outputs are moved into place: the `PARTIAL_FILES` (complete outputs of an earlier run
  untouched);
* stopped while the outputs are moved into place: the moves finish first (the signal waits), so the folder
  holds the complete new set, never a mix of old and new;
* stopped while writing the map: the outputs are complete and no (half-written) map.
"""

from __future__ import annotations

import json
import queue
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from cemslam.geometry.trajectory import read_tum
from cemslam.slam.outputs import OUTPUT_FILES, PARTIAL_FILES

MARKER = "@@ inside "
_LAUNCHER = '''
import functools, importlib, os, runpy, signal, sys, time

# Python's own SIGINT handler whatever the test runner inherited (a background job has SIGINT ignored).
signal.signal(signal.SIGINT, signal.default_int_handler)
target, nth, match, sent = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
importlib.import_module("cemslam.slam.pipeline")  # bind its imports now, so they are replaced below too
mod_name, _, attr = target.partition(":")
owner = importlib.import_module(mod_name)
*path, name = attr.split(".")
for part in path:
    owner = getattr(owner, part)
orig = getattr(owner, name)
calls = [0]

@functools.wraps(orig)
def wrapped(*args, **kwargs):
    if calls[0] < nth and match in repr(args):
        calls[0] += 1
        if calls[0] == nth:
            print("@@ inside " + target, file=sys.stderr, flush=True)
            deadline = time.monotonic() + 30
            while not os.path.exists(sent) and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.5)
    return orig(*args, **kwargs)

setattr(owner, name, wrapped)
if not path:  # a module-level function: also where it was imported by name
    for m in list(sys.modules.values()):
        if getattr(m, name, None) is orig and m is not owner:
            setattr(m, name, wrapped)
sys.argv = ["cemslam", *sys.argv[5:]]
runpy.run_module("cemslam.cli", run_name="__main__", alter_sys=True)
'''
FAST = ["--max-frames", "8"]
NO_MODEL = ["--set", "model.enabled=false"]
TIMEOUT_S = 60


def _interrupt(tmp_path: Path, seq: Path, out: Path, target: str, extra: list[str], nth: int = 1, match: str = ""
               ) -> tuple[int, str]:
    """Run ``cemslam run seq --out out`` with the ``nth`` call of ``target`` whose arguments' repr contains
    ``match`` wrapped; SIGINT at the marker. Returns (exit code, stderr after the marker)."""
    launcher, sent = tmp_path / "launch.py", tmp_path / "sigint_sent"
    launcher.write_text(_LAUNCHER)
    cmd = [sys.executable, str(launcher), target, str(nth), match, str(sent),
           "run", str(seq), "--out", str(out), "-q", *extra]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    assert p.stderr is not None
    lines: queue.Queue[str | None] = queue.Queue()

    def read(stream=p.stderr) -> None:  # noqa: ANN001
        for line in stream:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    seen: list[str] = []
    try:
        while True:
            line = lines.get(timeout=TIMEOUT_S)
            if line is None:
                pytest.fail(f"the run ended (rc {p.wait(timeout=TIMEOUT_S)}) before reaching {target}:\n"
                            + "".join(seen))
            if line.startswith(MARKER):
                break
            seen.append(line)
        p.send_signal(signal.SIGINT)
        sent.touch()
        rc = p.wait(timeout=TIMEOUT_S)
    except (queue.Empty, subprocess.TimeoutExpired):
        p.kill()
        pytest.fail(f"hangs at {target}:\n" + "".join(seen))
    rest = []
    while (line := lines.get(timeout=TIMEOUT_S)) is not None:
        rest.append(line)
    return rc, "".join(rest)


def _no_mess(out: Path, map_path: Path | None = None) -> None:
    left = [p.name for p in out.iterdir() if p.name.startswith(".")]
    assert not left, f"staging, temporary or lock files left behind: {left}"
    if map_path is not None:
        assert [p.name for p in map_path.parent.iterdir() if p.name.startswith(".")] == []


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("WARNING")]
    assert len(lines) == 1 and lines[0].startswith("cemslam: interrupted"), err
    return lines[0]


def _assert_partial(out: Path, n_tracked: int | None = None) -> None:
    info = json.loads((out / "report.partial.json").read_text())
    assert info["reason"] == "interrupted (Ctrl-C)"
    assert (out / "trajectory_raw.partial.tum").is_file()
    n = len(read_tum(out / "trajectory_raw.partial.tum"))
    assert n == info["frames_tracked"] and n > 0
    if n_tracked is not None:
        assert n == n_tracked


# (target wrapped, its call that stops, extra arguments, frames tracked by then: None = not fixed)
# (The sample has no loop; a loop is closed on the way back of `_there_and_back`, from its 12th frame on.)
LOOPS = [*NO_MODEL, "--set", "loops.min_frame_gap=6", "--set", "loops.min_keyframes_between_closures=0"]
BEFORE_OUTPUTS = {
    "tracking": ("cemslam.slam.tracker:Tracker.add_prepared", 5, [*FAST, *NO_MODEL], 4),
    "model_alignment": ("cemslam.slam.model_factors:ModelFactors.align_keyframe", 1, FAST, None),
    "loop_verification": ("cemslam.slam.loop_verify:LoopVerifier.verify", 1, LOOPS, None),
    "final_batch_optimization": ("cemslam.backend.pose_graph:PoseGraph.optimize", 1, [*FAST, *NO_MODEL], 8),
    "final_isam2": ("cemslam.backend.pose_graph:PoseGraph.incremental_estimate", 1,
                    [*FAST, *NO_MODEL, "--set", "backend.final_batch=false"], 8),
    "evaluation": ("cemslam.slam.pipeline:_evaluate", 1, [*FAST, *NO_MODEL], 8),
    "staging": ("cemslam.evaluation.report:markdown_report", 1, [*FAST, *NO_MODEL], 8),
    "plot": ("cemslam.evaluation.report:plot_top_view", 1, [*FAST, *NO_MODEL], 8),
}


def _there_and_back(sample_dir: Path, dst: Path, n: int = 12) -> Path:
    """A TUM folder of the sample's frames 0..n-1, then back to 0 (2n - 1 frames, 30 Hz): it revisits frames."""
    (dst / "rgb").mkdir(parents=True)
    (dst / "depth").mkdir()
    shutil.copy(sample_dir / "calibration.txt", dst)
    lists = {}
    for name in ("rgb", "depth"):
        rows = [ln.split() for ln in (sample_dir / f"{name}.txt").read_text().splitlines() if not ln.startswith("#")]
        lists[name] = rows
    lines: dict[str, list[str]] = {"rgb": [], "depth": []}
    for k, i in enumerate([*range(n), *range(n - 2, -1, -1)]):
        t = f"{1_000_000_000 + k / 30:.6f}"
        for name, ext in (("rgb", "jpg"), ("depth", "png")):
            shutil.copy(sample_dir / lists[name][i][1], dst / name / f"{t}.{ext}")
            lines[name].append(f"{t} {name}/{t}.{ext}")
    for name, rows in lines.items():
        (dst / f"{name}.txt").write_text("\n".join(rows) + "\n")
    return dst


@pytest.mark.parametrize("point", list(BEFORE_OUTPUTS))
def test_sigint_before_the_outputs_leaves_the_partial_files(sample_dir: Path, tmp_path: Path, point: str) -> None:
    target, nth, extra, n_tracked = BEFORE_OUTPUTS[point]
    out = tmp_path / "out"
    out.mkdir()
    seq = _there_and_back(sample_dir, tmp_path / "seq") if point == "loop_verification" else sample_dir
    old = {name: f"earlier run's {name}\n" for name in OUTPUT_FILES}
    for name, text in old.items():
        (out / name).write_text(text)
    rc, err = _interrupt(tmp_path, seq, out, target, extra, nth=nth)
    assert rc == 130, err
    line = _one_line(err)
    assert "partial" in line, line
    _assert_partial(out, n_tracked)
    for name, text in old.items():
        assert (out / name).read_text() == text, f"{name} of the earlier run changed"
    _no_mess(out)


def test_sigint_while_moving_the_outputs_gives_the_complete_new_set(sample_dir: Path, tmp_path: Path) -> None:
    """SIGINT during the second move out of the staging folder: the moves finish, then exit 130."""
    out = tmp_path / "out"
    out.mkdir()
    for name in [*OUTPUT_FILES, *PARTIAL_FILES]:
        (out / name).write_text("earlier run\n")
    rc, err = _interrupt(tmp_path, sample_dir, out, "os:replace", [*FAST, *NO_MODEL], nth=2,
                         match=".cemslam-partial-")
    assert rc == 130, err
    line = _one_line(err)
    assert str(out) in line, line
    for name in OUTPUT_FILES:
        assert (out / name).read_bytes() != b"earlier run\n", f"{name} is still the earlier run's: a mix"
    assert len(read_tum(out / "trajectory_optimized.tum")) == 8
    assert not [name for name in PARTIAL_FILES if (out / name).exists()]
    _no_mess(out)


def test_sigint_while_writing_the_map(sample_dir: Path, tmp_path: Path) -> None:
    out, map_path = tmp_path / "out", tmp_path / "map" / "room.ply"
    rc, err = _interrupt(tmp_path, sample_dir, out, "cemslam.backend.mapping:write_map",
                         [*FAST, *NO_MODEL, "--set", "output.plot=false", "--map", str(map_path)])
    assert rc == 130, err
    line = _one_line(err)
    assert "map" in line, line
    assert not map_path.exists()
    assert len(read_tum(out / "trajectory_optimized.tum")) == 8
    assert not [name for name in PARTIAL_FILES if (out / name).exists()]
    _no_mess(out, map_path)


def test_sigint_before_tracking(sample_dir: Path, tmp_path: Path) -> None:
    """SIGINT during the input checks (output folder locked, nothing tracked yet): exit 130, nothing left."""
    out = tmp_path / "out"
    rc, err = _interrupt(tmp_path, sample_dir, out, "cemslam.io.input_checks:run_input_checks", [*FAST, *NO_MODEL])
    assert rc == 130, err
    _one_line(err)
    assert not (out / "trajectory_raw.tum").exists()
    _no_mess(out)
