"""Start-up: which heavy libraries (torch, Open3D, matplotlib) a run loads.

Each check runs in a fresh interpreter, so what this test process has imported does not matter. Measured
start-up times: docs/tuning/startup.md.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cemslam.config import load_config
from cemslam.slam.frontends import uses_torch

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "synth_room"
HEAVY = ("torch", "open3d", "matplotlib")

_PRELUDE = f"""
import json
import sys

HEAVY = {HEAVY!r}


def loaded():
    return sorted(m for m in HEAVY if m in sys.modules)


seen = {{}}
"""

_RUN = """
import cemslam.slam.pipeline as pipeline

seen["after_import"] = loaded()
write_outputs = pipeline._write_outputs


def spy(*args, **kwargs):
    seen["before_outputs"] = loaded()
    return write_outputs(*args, **kwargs)


pipeline._write_outputs = spy
from cemslam.cli import main

seen["rc"] = main(["run", SAMPLE, "--out", OUT, "--set", "dataset.max_frames=2", "-q", *EXTRA])
seen["at_exit"] = loaded()
"""


def _probe(body: str, **names: object) -> dict:
    """Run ``body`` in a fresh interpreter (with ``names`` bound) and return its ``seen`` dict."""
    bindings = "".join(f"{k} = {v!r}\n" for k, v in names.items())
    code = _PRELUDE + bindings + textwrap.dedent(body) + "\nprint('SEEN ' + json.dumps(seen))\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("SEEN ")]
    assert lines, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(lines[-1][len("SEEN "):])


def _run_two_frames(tmp_path: Path, *extra: str) -> dict:
    seen = _probe(_RUN, SAMPLE=str(SAMPLE), OUT=str(tmp_path / "out"), EXTRA=list(extra))
    assert seen["rc"] == 0
    poses = [ln for ln in (tmp_path / "out" / "trajectory_raw.tum").read_text().splitlines() if not ln.startswith("#")]
    assert len(poses) == 2
    assert (tmp_path / "out" / "trajectory.png").is_file()
    return seen


def test_cli_import_loads_no_heavy_library() -> None:
    seen = _probe('import cemslam.cli\nseen["after_import"] = loaded()\n')
    assert seen["after_import"] == []


def test_config_and_frontend_modules_import_without_heavy_libraries() -> None:
    seen = _probe("""
        import cemslam.config
        import cemslam.frontend.odometry
        import cemslam.frontend.odometry_config
        import cemslam.frontend.odometry_open3d
        import cemslam.frontend.protocol
        import cemslam.slam.pipeline

        cemslam.config.load_config(None, [])
        seen["after_import"] = loaded()
    """)
    assert seen["after_import"] == []


def test_classical_run_without_model_loads_neither_torch_nor_open3d(tmp_path: Path) -> None:
    seen = _run_two_frames(tmp_path, "--set", "model.enabled=false")
    assert seen["after_import"] == []
    assert seen["before_outputs"] == []  # tracking, optimisation and evaluation: none of the three
    assert seen["at_exit"] == []  # (the plot is drawn with OpenCV)


def test_default_run_loads_neither_before_the_model_aligns_a_keyframe(tmp_path: Path) -> None:
    """Two frames make no keyframe past the first: the keyframe model is never made, Open3D never imported."""
    seen = _run_two_frames(tmp_path)
    assert seen["before_outputs"] == []
    assert seen["at_exit"] == []


@pytest.mark.parametrize("in_process", [False, True])
def test_a_run_with_the_keyframe_model_loads_open3d_where_the_model_is_but_not_torch(tmp_path: Path,
                                                                                      in_process: bool) -> None:
    """Three frames with a keyframe every two: the model aligns frame 2, which needs Open3D; torch is never needed.
    By default the model is in its worker process (`runtime.model_process`), so the tracking process loads neither."""
    extra = ["--set", "dataset.max_frames=3", "--set", "keyframes.max_frames=2"]
    if in_process:
        extra += ["--set", "runtime.model_process=false"]
    seen = _probe(_RUN, SAMPLE=str(SAMPLE), OUT=str(tmp_path / "out"), EXTRA=extra)
    assert seen["rc"] == 0
    assert seen["before_outputs"] == (["open3d"] if in_process else [])
    assert "torch" not in seen["at_exit"]
    report = json.loads((tmp_path / "out" / "report.json").read_text())["model"]
    assert report["keyframes_fused"] >= 1 and report.get("worker_process", False) is not in_process


@pytest.mark.parametrize(("overrides", "expected"), [
    ([], False),
    (["model.enabled=false"], False),
    (["frontend.method=open3d_legacy"], False),
    (["frontend.method=open3d_tensor"], False),
    (["frontend.method=cemnet"], True),
    (["frontend.method=cemnet2"], True),
    (["dataset.rgb_only=true"], True),
])
def test_uses_torch(overrides: list[str], expected: bool) -> None:
    assert uses_torch(load_config(None, overrides)) is expected
