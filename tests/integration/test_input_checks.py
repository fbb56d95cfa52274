"""Input checks in a whole run: listed in report.json, a report.md line and a summary note only when one failed;
the run itself goes on unchanged."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.cli import main
from cemslam.config import load_config
from cemslam.slam.pipeline import run_sequence

CopySample = Callable[[Path, int], Path]  # the conftest fixture `copy_sample`

N = 6


def _copy(copy_sample: CopySample, dst: Path, gt_offset_s: float = 0.0) -> Path:
    """The first N frames of the sample; ground-truth timestamps shifted by ``gt_offset_s``."""
    copy_sample(dst, N)
    gt = [ln.split(maxsplit=1) for ln in (dst / "groundtruth.txt").read_text().splitlines()
          if ln and not ln.startswith("#")]
    (dst / "groundtruth.txt").write_text("".join(f"{float(t) + gt_offset_s:.6f} {rest}\n" for t, rest in gt))
    return dst


def test_checks_are_listed_and_silent_on_good_input(tmp_path: Path, copy_sample: CopySample) -> None:
    result = run_sequence(_copy(copy_sample, tmp_path / "seq"), tmp_path / "out", load_config(None, ["output.plot=false"]))
    checks = json.loads((tmp_path / "out" / "report.json").read_text())["input_checks"]
    assert [c["check"] for c in checks] == ["colour_depth_lists", "depth_unit", "depth_steps", "timestamp_unit",
                                            "intrinsics", "groundtruth_overlap", "colour_depth_registration"]
    assert all(c["ok"] for c in checks) and checks == result.report["input_checks"]
    assert "input checks" not in (tmp_path / "out" / "report.md").read_text()
    assert not (tmp_path / "out" / ".cemslam.lock").exists()


def test_a_failed_check_warns_and_the_run_goes_on(tmp_path: Path, copy_sample: CopySample,
                                                  capsys: pytest.CaptureFixture[str],
                                                  caplog: pytest.LogCaptureFixture) -> None:
    good = run_sequence(_copy(copy_sample, tmp_path / "good"), tmp_path / "good_out",
                        load_config(None, ["output.plot=false"]))
    seq = _copy(copy_sample, tmp_path / "seq", gt_offset_s=1000.0)
    rc = main(["run", str(seq), "--out", str(tmp_path / "out"), "-q", "--set", "output.plot=false"])
    assert rc == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    failed = [c for c in report["input_checks"] if not c["ok"]]
    assert [c["check"] for c in failed] == ["groundtruth_overlap"]
    assert f"- input checks: 1 warnings (the input reads fine but looks wrong)\n  - groundtruth_overlap: " \
           f"{failed[0]['message']}" in (tmp_path / "out" / "report.md").read_text()
    assert "input warnings: groundtruth_overlap (see report.md)" in capsys.readouterr().out
    warnings = [r.getMessage() for r in caplog.records if r.name == "cemslam.io.input_checks"]
    assert len(warnings) == 1 and "groundtruth.txt covers" in warnings[0]
    # The checks only warn: the trajectories are those of the same images with good ground truth.
    # (the optimized one up to the keyframe model's run-to-run noise: Open3D's TSDF integration)
    np.testing.assert_array_equal(np.loadtxt(tmp_path / "out" / "trajectory_raw.tum"),
                                  np.loadtxt(good.out_dir / "trajectory_raw.tum"))
    np.testing.assert_allclose(np.loadtxt(tmp_path / "out" / "trajectory_optimized.tum"),
                               np.loadtxt(good.out_dir / "trajectory_optimized.tum"), rtol=0, atol=1e-4)


def test_swapped_lists_are_named_as_the_likely_cause_of_the_error(tmp_path: Path, copy_sample: CopySample,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    seq = _copy(copy_sample, tmp_path / "seq")
    rgb, depth = (seq / "rgb.txt").read_text(), (seq / "depth.txt").read_text()
    (seq / "rgb.txt").write_text(depth)
    (seq / "depth.txt").write_text(rgb)
    rc = main(["run", str(seq), "--out", str(tmp_path / "out"), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1
    assert err[0].startswith(f"cemslam: error: {seq}: need at least 2 readable frames, found 0; likely cause: "
                             "frame 0: rgb.txt and depth.txt look swapped")
    assert not (tmp_path / "out" / ".cemslam.lock").exists()


def test_depth_not_registered_to_colour_is_warned_and_the_run_goes_on(tmp_path: Path, copy_sample: CopySample,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    seq = _copy(copy_sample, tmp_path / "seq")
    for p in (seq / "depth").iterdir():  # depth 16 px to the right of its colour image
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        moved = np.zeros_like(d)
        moved[:, 16:] = d[:, :-16]
        assert cv2.imwrite(str(p), moved)
    rc = main(["run", str(seq), "--out", str(tmp_path / "out"), "-q", "--set", "output.plot=false"])
    assert rc == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    failed = [c for c in report["input_checks"] if not c["ok"]]
    assert [c["check"] for c in failed] == ["colour_depth_registration"]
    assert failed[0]["details"]["median_offset_px"] == pytest.approx(16, abs=1.5)
    assert f"  - colour_depth_registration: {failed[0]['message']}" in (tmp_path / "out" / "report.md").read_text()
    assert "input warnings: colour_depth_registration (see report.md)" in capsys.readouterr().out
    assert len(np.loadtxt(tmp_path / "out" / "trajectory_raw.tum")) == N
