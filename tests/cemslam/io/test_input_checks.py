"""Input checks: each one fails on a bad twin of the bundled sample (a few frames copied and edited) and passes
on the sample itself, on the copy and on the real 7-Scenes excerpt."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.errors import CalibrationError, DatasetError, DepthUnitError
from cemslam.geometry.trajectory import read_tum
from cemslam.io.input_checks import (
    CheckResult,
    check_depth_steps,
    check_depth_unit,
    check_groundtruth_overlap,
    check_intrinsics_fit,
    check_sequence_intrinsics,
    check_swapped_lists,
    check_timestamp_unit,
    explain_sequence_error,
    note_likely_cause,
    run_input_checks,
)
from cemslam.io.tum import DatasetConfig, TumSequence

CopySample = Callable[[Path, int], Path]  # the conftest fixture `copy_sample`

CHECKS = ["colour_depth_lists", "depth_unit", "depth_steps", "timestamp_unit", "intrinsics", "groundtruth_overlap",
          "colour_depth_registration"]


def _edit_depth(root: Path, fn) -> None:  # noqa: ANN001
    """Rewrite every depth PNG of ``root`` as ``fn(values)`` ((H, W) uint16 -> (H, W) uint16)."""
    for p in (root / "depth").iterdir():
        assert cv2.imwrite(str(p), fn(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))


def _scale_times(root: Path, factor: float, files: tuple[str, ...] = ("rgb.txt", "depth.txt", "groundtruth.txt"),
                 offset: float = 0.0) -> None:
    """Timestamps of ``files`` -> timestamp * factor + offset."""
    for name in files:
        lines = []
        for ln in (root / name).read_text().splitlines():
            if ln and not ln.startswith("#"):
                t, rest = ln.split(maxsplit=1)
                ln = f"{float(t) * factor + offset:.6f} {rest}"
            lines.append(ln)
        (root / name).write_text("\n".join(lines) + "\n")


def _by_name(results: list[CheckResult]) -> dict[str, CheckResult]:
    return {r.check: r for r in results}


def _all_pass(root: Path, caplog: pytest.LogCaptureFixture, config: DatasetConfig | None = None) -> None:
    seq = TumSequence(root, config)
    gt = read_tum(seq.groundtruth_path) if seq.groundtruth_path else None
    with caplog.at_level(logging.WARNING, logger="cemslam.io.input_checks"):
        results = run_input_checks(seq, gt, 0.02)
    assert [r.check for r in results] == CHECKS
    assert all(r.ok for r in results), [r.message for r in results if not r.ok]
    assert not [r for r in caplog.records if r.name == "cemslam.io.input_checks"]


def _failed(root: Path, check: str, caplog: pytest.LogCaptureFixture, config: DatasetConfig | None = None
            ) -> CheckResult:
    """The one failed check of ``root``, which must be ``check``, and its one warning line."""
    seq = TumSequence(root, config)
    gt = read_tum(seq.groundtruth_path) if seq.groundtruth_path else None
    with caplog.at_level(logging.WARNING, logger="cemslam.io.input_checks"):
        results = run_input_checks(seq, gt, 0.02)
    failed = [r for r in results if not r.ok]
    assert [r.check for r in failed] == [check]
    warnings = [r.getMessage() for r in caplog.records if r.name == "cemslam.io.input_checks"]
    assert len(warnings) == 1 and "\n" not in warnings[0] and failed[0].message in warnings[0]
    return failed[0]


def test_the_sample_passes_every_check(sample_dir: Path, caplog: pytest.LogCaptureFixture) -> None:
    _all_pass(sample_dir, caplog)


def test_a_copy_of_the_sample_passes_every_check(tmp_path: Path,
        copy_sample: CopySample,
        caplog: pytest.LogCaptureFixture) -> None:
    _all_pass(copy_sample(tmp_path / "seq", 5), caplog)


@pytest.mark.needs_data("7scenes_seq_a")
def test_the_real_excerpt_passes_every_check(shared_data: Path, caplog: pytest.LogCaptureFixture) -> None:
    _all_pass(shared_data / "7scenes_seq_a", caplog)


def test_depth_scale_of_another_unit_is_warned_with_the_right_scale(tmp_path: Path, copy_sample: CopySample,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    r = _failed(root, "depth_unit", caplog, DatasetConfig(depth_scale=1.0))  # TUM's 1/5000 m read as metres
    assert r.details["suggested_depth_scale"] == 5000.0
    assert "--set dataset.depth_scale=5000" in r.message and r.details["median_m"] > 1000


def test_depth_in_metres_read_as_tum_units_suggests_1(tmp_path: Path, copy_sample: CopySample,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _edit_depth(root, lambda d: np.round(d / 5000.0).astype(np.uint16))  # whole metres, 1 unit = 1 m
    r = _failed(root, "depth_unit", caplog)
    assert r.details["suggested_depth_scale"] == 1.0 and r.details["median_m"] < 0.01


def test_millimetre_depth_read_with_5000_in_a_close_scene(tmp_path: Path, copy_sample: CopySample,
                                                          caplog: pytest.LogCaptureFixture) -> None:
    """Millimetres read as 1/5000 m: 5x too near, caught when that is below 0.2 m (here a 0.7 m scene); the depth
    steps (1 mm where 0.06 mm would be expected at 0.14 m) say so too, and both name 1000."""
    root = copy_sample(tmp_path / "seq", 5)
    _edit_depth(root, lambda d: (d / 4.0 / 5.0).astype(np.uint16))  # a scene 4x nearer, in millimetres
    seq = TumSequence(root)
    failed = {r.check: r for r in run_input_checks(seq, None, 0.02) if not r.ok}
    assert sorted(failed) == ["depth_steps", "depth_unit"]
    assert {r.details["suggested_depth_scale"] for r in failed.values()} == {1000.0}


def _structured_light(z_m: np.ndarray) -> np.ndarray:
    """Depth (metres) as a structured-light sensor measures it: an eighth of a pixel of disparity, f b = 43.5 px m."""
    q = np.round(8.0 * 43.5 / np.maximum(z_m, 1e-6)) / 8.0
    return np.where(z_m > 0, 43.5 / np.maximum(q, 1e-6), 0.0)


def test_millimetres_read_as_tum_units_are_caught_by_the_depth_steps(tmp_path: Path, copy_sample: CopySample,
                                                                    caplog: pytest.LogCaptureFixture) -> None:
    """The same sensor-like depth: in TUM units nothing is said; in millimetres read at 5000 (5x too near, a median
    depth still plausible) the steps are 5x too coarse, and the warning names depth_scale 1000."""
    tum = copy_sample(tmp_path / "tum", 5)
    _edit_depth(tum, lambda d: np.round(_structured_light(d / 5000.0) * 5000.0).astype(np.uint16))
    _all_pass(tum, caplog)
    mm = copy_sample(tmp_path / "mm", 5)
    _edit_depth(mm, lambda d: np.round(_structured_light(d / 5000.0) * 1000.0).astype(np.uint16))
    r = _failed(mm, "depth_steps", caplog)
    assert r.details["suggested_depth_scale"] == 1000.0 and 4.0 < r.details["step_ratio"] < 7.0
    assert "--set dataset.depth_scale=1000" in r.message
    assert check_depth_steps(TumSequence(mm, DatasetConfig(depth_scale=1000.0))).ok


@pytest.mark.needs_data("7scenes_seq_a", "tum_fr1_rpy_dev", "bonn_crowd_dev", "tum_fr1_rpy_dev_b", "bonn_crowd_dev_b")
def test_the_depth_steps_are_silent_on_every_real_folder(shared_data: Path) -> None:
    for name in ("7scenes_seq_a", "tum_fr1_rpy_dev", "bonn_crowd_dev", "tum_fr1_rpy_dev_b", "bonn_crowd_dev_b"):
        r = check_depth_steps(TumSequence(shared_data / name))
        assert r.ok and 0.8 < r.details["step_ratio"] < 1.5, (name, r.details)  # (measured 0.97-1.16)


def test_depth_in_no_usual_unit_is_fatal(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _edit_depth(root, lambda d: np.where(d > 0, 15, 0).astype(np.uint16))
    with pytest.raises(DepthUnitError, match="no depth scale among"):
        check_depth_unit(TumSequence(root))


def test_depth_unit_passes_at_the_right_scale_after_rescaling(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _edit_depth(root, lambda d: (d / 5.0).astype(np.uint16))  # millimetres
    r = check_depth_unit(TumSequence(root, DatasetConfig(depth_scale=1000.0)))
    assert r.ok and r.details["median_m"] == pytest.approx(2.73, abs=0.05)


@pytest.mark.parametrize(("factor", "unit"), [(1e3, "milliseconds"), (1e9, "nanoseconds")])
def test_timestamps_not_in_seconds(tmp_path: Path, copy_sample: CopySample, caplog: pytest.LogCaptureFixture, factor: float,
                                   unit: str) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _scale_times(root, factor)
    r = _failed(root, "timestamp_unit", caplog)
    assert r.details["implied_unit"] == unit and r.details["factor_to_s"] == pytest.approx(1 / factor)
    assert unit in r.message and "30.0 frames/s" in r.message


def test_timestamps_in_seconds_at_a_slow_rate_pass(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _scale_times(root, 30.0)  # 1 frame/s
    r = check_timestamp_unit(TumSequence(root))
    assert r.ok and r.details["frame_rate_hz"] == pytest.approx(1.0, rel=1e-3)


def test_intrinsics_with_an_implausible_field_of_view(tmp_path: Path, copy_sample: CopySample,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    (root / "calibration.txt").write_text("29.25 29.25 160 120\n")  # 160 deg
    r = _failed(root, "intrinsics", caplog)
    assert "field of view" in r.message and "suggested_intrinsics" not in r.details


def test_calibration_of_twice_the_resolution_suggests_the_halved_values(tmp_path: Path, copy_sample: CopySample,
                                                                        caplog: pytest.LogCaptureFixture) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    (root / "calibration.txt").write_text("585 585 319 239\n")  # of 640x480, for the 320x240 images
    r = _failed(root, "intrinsics", caplog)
    assert r.details["calibration_scale"] == 2.0
    assert r.details["suggested_intrinsics"] == pytest.approx([292.5, 292.5, 159.25, 119.25])
    assert '--intrinsics "292.5 292.5 159.25 119.25"' in r.message


def test_calibration_of_half_the_resolution_suggests_the_doubled_values() -> None:
    r = check_intrinsics_fit(585.0, 585.0, 319.5, 239.5, 1280, 960)  # of 640x480, for 1280x960 images
    assert not r.ok and r.details["calibration_scale"] == 0.5
    assert r.details["suggested_intrinsics"] == pytest.approx([1170.0, 1170.0, 639.5, 479.5])
    assert "of images half this size" in r.message


def test_calibration_outside_the_image_names_the_scaled_values(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    (root / "calibration.txt").write_text("585 585 320.5 240.5\n")  # principal point outside 320x240
    with pytest.raises(CalibrationError, match=r"outside the 320x240 image.*--intrinsics \"292.5 292.5 160 120\""):
        run_input_checks(TumSequence(root), None, 0.02)


def test_intrinsics_that_fit_pass(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    assert check_sequence_intrinsics(TumSequence(root)).ok
    assert check_intrinsics_fit(517.3, 516.5, 318.6, 255.3, 640, 480).ok  # TUM fr1


def test_swapped_colour_and_depth_lists(tmp_path: Path, copy_sample: CopySample, caplog: pytest.LogCaptureFixture) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    rgb, depth = (root / "rgb.txt").read_text(), (root / "depth.txt").read_text()
    (root / "rgb.txt").write_text(depth)
    (root / "depth.txt").write_text(rgb)
    seq = TumSequence(root)
    with caplog.at_level(logging.WARNING, logger="cemslam.io.input_checks"):
        results = _by_name(run_input_checks(seq, None, 0.02))
    assert not results["colour_depth_lists"].ok and "look swapped" in results["colour_depth_lists"].message
    assert results["depth_unit"].ok  # (no 16-bit depth to judge)
    assert len([r for r in caplog.records if "look swapped" in r.getMessage()]) == 1


def test_depth_list_of_colour_images(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    (root / "depth.txt").write_text((root / "rgb.txt").read_text())
    r = check_swapped_lists(TumSequence(root))
    assert not r.ok and "depth.txt lists 8-bit images" in r.message
    assert check_swapped_lists(TumSequence(copy_sample(tmp_path / "ok", 5))).ok


def test_groundtruth_of_other_times(tmp_path: Path, copy_sample: CopySample, caplog: pytest.LogCaptureFixture) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _scale_times(root, 1.0, files=("groundtruth.txt",), offset=1000.0)
    r = _failed(root, "groundtruth_overlap", caplog)
    assert r.details["frames_covered"] == 0
    assert "1000001000.000000" in r.message and "1000000000.000000" in r.message


def test_groundtruth_overlap_passes_on_partial_cover_and_without_ground_truth(tmp_path: Path,
        copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    seq = TumSequence(root)
    gt = read_tum(root / "groundtruth.txt")
    assert check_groundtruth_overlap(seq, gt.subset(np.arange(2)), 0.02).details["frames_covered"] == 2
    assert check_groundtruth_overlap(seq, None, 0.02).ok


def test_rgb_only_skips_the_depth_checks(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _edit_depth(root, lambda d: np.where(d > 0, 15, 0).astype(np.uint16))  # fatal when read
    seq = TumSequence(root, DatasetConfig(rgb_only=True))
    assert check_depth_unit(seq).ok and check_swapped_lists(seq).ok


def test_result_dict() -> None:
    r = CheckResult("x", False, "looks wrong", {"a": 1.0})
    assert r.to_dict() == {"check": "x", "ok": False, "message": "looks wrong", "details": {"a": 1.0}}


def test_no_matching_timestamps_in_milliseconds_says_so(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    _scale_times(root, 1e3, files=("rgb.txt",))
    _scale_times(root, 1e3, files=("depth.txt",), offset=5.0)  # 5 ms after the colour: no match within 0.02
    with pytest.raises(DatasetError) as e:
        TumSequence(root)
    err = explain_sequence_error(root, e.value)
    assert str(err).startswith(f"{e.value} (median frame interval 33.3")
    assert "look like milliseconds" in str(err) and "\n" not in str(err)
    bad_list = DatasetError("depth.txt:3: bad timestamp")
    assert explain_sequence_error(copy_sample(tmp_path / "ok", 5), bad_list) is bad_list  # seconds: unchanged


def test_note_likely_cause_names_swapped_lists_only() -> None:
    swapped = CheckResult("colour_depth_lists", False, "rgb.txt and depth.txt look swapped: ...")
    e = DatasetError("frames 0-9: 10 bad frames in a row")
    e.partial_message = "stopped"  # type: ignore[attr-defined]
    note_likely_cause(e, [CheckResult("depth_unit", False, "x"), swapped])
    assert str(e) == "frames 0-9: 10 bad frames in a row; likely cause: rgb.txt and depth.txt look swapped: ..."
    assert e.partial_message == "stopped"  # type: ignore[attr-defined]
    other = DatasetError("frames 0-9: 10 bad frames in a row")
    note_likely_cause(other, [CheckResult("depth_unit", False, "x")])
    assert str(other) == "frames 0-9: 10 bad frames in a row"
