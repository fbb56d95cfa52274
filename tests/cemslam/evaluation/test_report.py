"""Run report lines: the covariance calibration's."""

from __future__ import annotations

from cemslam.evaluation.report import _calibration_line


def test_calibration_line_names_each_kind_its_scale_and_ratio() -> None:
    line = _calibration_line({"model": {"n": 3, "ratio": None, "scale": 17.25},
                              "keyframe": {"n": 140, "ratio": 0.058, "scale": 17.25}})
    assert line == ("- covariance calibration: keyframe x17.2 (140 factors, disagreement ratio 0.058); "
                    "model x17.2 (3 factors, pooled)")
    assert _calibration_line({}) == "- covariance calibration: off"
