"""``cemslam run --rrd`` / ``--rerun`` on the sample: the recording read back, the outputs unchanged by logging, the
viewer spawned (a stand-in on PATH), no Rerun import without the flags, one line without the SDK."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from cemslam.cli import main
from cemslam.slam.viewer import ENTITIES, recording_summary

CopySample = Callable[[Path, int], Path]
N = 10


def test_rrd_records_the_run_and_changes_none_of_its_outputs(copy_sample: CopySample, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    seq = copy_sample(tmp_path / "seq", N)
    rrd = tmp_path / "rec" / "run.rrd"
    common = [str(seq), "-q", "--map", str(tmp_path / "map.ply"), "--set", "map.kind=points"]
    assert main(["run", "--out", str(tmp_path / "plain"), *common]) == 0
    assert main(["run", "--out", str(tmp_path / "logged"), *common, "--rrd", str(rrd), "--set", "viewer.every=3"]) == 0
    for name in ("trajectory_raw.tum", "trajectory_optimized.tum"):  # (bit for bit)
        assert (tmp_path / "plain" / name).read_bytes() == (tmp_path / "logged" / name).read_bytes(), name

    rec = recording_summary(rrd)
    assert rec[ENTITIES["camera"]]["frames"] == list(range(N))
    for what in ("image", "depth"):
        assert rec[ENTITIES[what]]["frames"] == [0, 3, 6, 9], what
    assert rec[ENTITIES["flow"]]["frames"] == [3, 6, 9]
    assert rec[ENTITIES["keyframes"]]["frames"][0] == 0
    assert rec[ENTITIES["ground_truth"]]["static"]
    for what in ("raw", "optimized", "map"):
        assert rec[ENTITIES[what]]["frames"] == [N - 1], what
    assert "Points3D:positions" in rec[ENTITIES["map"]]["components"]
    assert ENTITIES["dynamic_mask"] not in rec or not rec[ENTITIES["dynamic_mask"]]["frames"]  # (classical)
    rerun_cli = pytest.importorskip("rerun_cli")  # the viewer's own check that it can load the recording
    verify = subprocess.run([str(Path(rerun_cli.__file__).parent / "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0 and "verified without error" in verify.stdout + verify.stderr, verify.stderr


def test_the_cemnet2_dynamic_mask_is_recorded(copy_sample: CopySample, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    seq, rrd = copy_sample(tmp_path / "seq", 5), tmp_path / "run.rrd"
    assert main(["run", str(seq), "--out", str(tmp_path / "out"), "-q", "--frontend", "cemnet2", "--rrd", str(rrd),
                 "--set", "viewer.every=2"]) == 0
    rec = recording_summary(rrd)
    assert rec[ENTITIES["dynamic_mask"]]["frames"] == [2, 4]  # (frame 0 has no flow, so no mask)
    assert "SegmentationImage:buffer" in rec[ENTITIES["dynamic_mask"]]["components"]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_rerun_spawns_the_viewer_on_path_and_streams_to_it_and_to_rrd(copy_sample: CopySample, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """A stand-in ``rerun`` on PATH records how it was started and runs the real one as a headless gRPC server
    that saves what it receives (no display needed)."""
    rerun_cli = pytest.importorskip("rerun_cli")
    real = Path(rerun_cli.__file__).parent / "rerun"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    bin_dir, got = tmp_path / "bin", tmp_path / "received.rrd"
    bin_dir.mkdir()
    (bin_dir / "rerun").write_text(f'#!/bin/sh\necho "$$ $@" > {bin_dir}/args\n'
                                   f'exec {real} --serve-grpc --save {got} "$@" > {bin_dir}/log 2>&1\n')
    (bin_dir / "rerun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    seq = copy_sample(tmp_path / "seq", 4)
    try:
        assert main(["run", str(seq), "--out", str(tmp_path / "out"), "-q", "--rerun", "--set", f"viewer.port={port}",
                     "--rrd", str(tmp_path / "saved.rrd")]) == 0  # (both: shown and saved)
        assert f"--port={port}" in (bin_dir / "args").read_text()
        assert recording_summary(tmp_path / "saved.rrd")[ENTITIES["camera"]]["frames"] == list(range(4))
        deadline = time.monotonic() + 20.0
        frames: list[int] = []
        while time.monotonic() < deadline and frames != list(range(4)):  # (the server writes as it receives)
            time.sleep(0.2)
            if got.is_file():
                frames = recording_summary(got).get(ENTITIES["camera"], {}).get("frames", [])
        assert frames == list(range(4))
    finally:
        if (bin_dir / "args").is_file():
            os.kill(int((bin_dir / "args").read_text().split()[0]), signal.SIGTERM)


def test_without_the_flags_rerun_is_never_imported(sample_dir: Path, tmp_path: Path) -> None:
    code = ("import sys; import cemslam.slam.viewer; from cemslam.cli import main; "
            f"rc = main(['run', {str(sample_dir)!r}, '--out', {str(tmp_path / 'out')!r}, '--max-frames', '3', '-q']); "
            "print(rc, sorted(m for m in sys.modules if m.split('.')[0] in ('rerun', 'rerun_bindings')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True).stdout
    assert out.splitlines()[-1] == "0 []"


def test_without_rerun_the_flag_is_one_line(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # (import rerun raises ImportError)
    assert main(["run", str(sample_dir), "--out", str(tmp_path / "out"), "--rrd", str(tmp_path / "r.rrd")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and 'pip install "cemslam[viewer]"' in err
    assert not (tmp_path / "out").exists()  # (refused before the run)
