"""Smoke test of ``cemslam bench`` (a few frames, two front ends incl. an Open3D peer) and its scaling run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from cemslam.cli import main


def test_bench_smoke(sample_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "bench"
    rc = main(["bench", str(sample_dir), "--out", str(out), "--frontends", "classical,open3d_tensor", "--max-frames", "6",
               "-q"])
    assert rc == 0
    res = json.loads((out / "bench.json").read_text())
    assert res["machine"]["cores"] >= 1 and res["machine"]["cpu"]
    assert {"python", "torch", "open3d", "gtsam"} <= set(res["machine"]["versions"])
    (seq,) = res["sequences"]
    rows = {r["frontend"]: r for r in seq["rows"]}
    assert set(rows) == {"classical", "open3d_tensor"}
    for r in rows.values():
        assert r["n_frames"] == 6
        assert r["fps"] > 0 and r["peak_rss_mb"] > 50
        assert set(r["frame_ms"]) >= {"p50", "p90", "p99"}
        assert r["frame_ms"]["p50"] <= r["frame_ms"]["p90"] <= r["frame_ms"]["p99"]
        # the whole process (interpreter start, imports, run, outputs) is longer than the run it holds
        assert r["process_wall_s"] > r["run_s"] > 0 and r["startup_s"] == r["process_wall_s"] - r["run_s"]
        assert r["process_cpu_s"] > 0.2  # (an interpreter that imports NumPy, OpenCV and GTSAM, and runs)
        for kind in ("raw", "optimized"):
            m = r["metrics"][kind]
            assert {"rpe_frame_trans_m", "rpe_frame_rot_deg", "rpe_second_trans_m", "ate_m"} <= set(m)
            assert 0 <= m["rpe_frame_trans_m"] < 0.05  # synthetic, exact ground truth
    assert rows["open3d_tensor"]["ratios"]["fps_vs_open3d_tensor"] == 1.0
    assert rows["classical"]["ratios"]["rpe_frame_trans_vs_open3d_legacy_raw"] is None  # peer not in this run
    assert "open3d_tensor" in rows["open3d_tensor"]["name"]
    for name in seq["plots"].values():
        assert (out / name).stat().st_size > 0
    md = (out / "bench.md").read_text()
    assert "| classical | raw |" in md and "Machine:" in md and "| CPU s |" in md
    assert set(res["core_speed_start"]) == set(res["core_speed_end"]) == {"one_core_s", "all_cores_s"}
    assert "Core speed" in md and " s on all cores" in md


def test_scaling_summary_and_plot(sample_dir: Path, tmp_path: Path, monkeypatch) -> None:
    """The scaling run's bookkeeping (children replaced by a fake with known numbers)."""
    from cemslam import bench

    def fake_child(seq: Path, out: Path, overrides: list[str], timeout_s: float | None = None) -> dict:
        n = int(next(o for o in overrides if o.startswith("dataset.max_frames=")).split("=")[1])
        return {"n_frames": n, "run_s": 0.01 * n, "timing": {"fps": 100.0, "frame_ms": {"p50": 10.0}},
                "peak_rss_mb": 500.0 + 0.001 * n, "rss_after_imports_mb": 400.0, "keyframes": n // 10,
                "loop_closures": 0}

    monkeypatch.setattr(bench, "_run_child", fake_child)
    sc = bench.run_scaling(sample_dir, tmp_path, [1000, 100, 10000], "classical", [])
    assert [r["n_frames"] for r in sc["rows"]] == [100, 1000, 10000]
    assert abs(sc["peak_rss_change"] - 9.0 / 501.0) < 1e-9
    assert abs(sc["time_per_frame_ratio"] - 1.0) < 1e-9
    assert (tmp_path / "scaling.png").stat().st_size > 0
    md = bench.markdown_table({"command": "x", "machine": bench.machine_info(), "load_start": [0.0], "load_end": [0.0],
                               "sequences": [], "scaling": sc})
    assert "| 10000 |" in md and "Scaling" in md


def test_bench_rejects_unknown_frontend(sample_dir: Path, tmp_path: Path, capsys) -> None:
    assert main(["bench", str(sample_dir), "--out", str(tmp_path / "b"), "--frontends", "classical,orbslam"]) == 1
    assert "orbslam" in capsys.readouterr().err


def test_core_speed_times_one_core_then_all_at_once() -> None:
    from cemslam import bench

    speed = bench.core_speed()
    assert set(speed) == {"one_core_s", "all_cores_s"}
    assert len(speed["all_cores_s"]) == (os.cpu_count() or 1)
    assert all(0.0 < t < 60.0 for t in [speed["one_core_s"], *speed["all_cores_s"]])
    assert speed["all_cores_s"] == sorted(speed["all_cores_s"])
    md = bench.markdown_table({"command": "x", "machine": bench.machine_info(), "load_start": [0.0], "load_end": [0.0],
                               "core_speed_start": speed, "core_speed_end": {}, "sequences": []})
    assert f"at start {speed['one_core_s']:.2f} s alone" in md and "at end n/a" in md


def test_children_cpu_counts_a_finished_child_and_its_own_children() -> None:
    from cemslam import bench

    # A child that starts a grandchild; each burns CPU and prints the CPU time it used.
    burn = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.2: pass\nprint(time.process_time())"
    code = (f"import subprocess, sys\nout = subprocess.run([sys.executable, '-c', {burn!r}], capture_output=True, "
            f"text=True).stdout\nexec({burn!r})\nprint(out.strip())")
    before = bench._children_cpu_s()
    own, grandchild = (float(x) for x in subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                                        check=True).stdout.split())
    after = bench._children_cpu_s()
    assert after - before >= own + grandchild - 0.02  # (both, within the clock's resolution)
