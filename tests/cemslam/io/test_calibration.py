"""Calibration lines: ``fx fy cx cy`` with or without OpenCV distortion coefficients (file, config, errors)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cemslam.config import Config, load_dataclass
from cemslam.errors import CalibrationError, ConfigError
from cemslam.io.calibration import read_calibration, split_calibration
from cemslam.io.tum import DatasetConfig

FR1 = "517.3 516.5 318.6 255.3 0.2624 -0.9531 -0.0054 0.0026 1.1633"
"""TUM fr1: fx fy cx cy k1 k2 p1 p2 k3."""


def _calib(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "calibration.txt"
    p.write_text(text)
    return p


def test_four_values_have_no_distortion(tmp_path: Path) -> None:
    assert read_calibration(_calib(tmp_path, "292.5 292.5 160 120\n")) == ((292.5, 292.5, 160.0, 120.0), ())


def test_eight_values_are_k1_k2_p1_p2(tmp_path: Path) -> None:
    got = read_calibration(_calib(tmp_path, "# fx fy cx cy k1 k2 p1 p2\n500 501 320 240 0.1 -0.05 0.001 -0.002\n"))
    assert got == ((500.0, 501.0, 320.0, 240.0), (0.1, -0.05, 0.001, -0.002))


def test_nine_values_tum_fr1(tmp_path: Path) -> None:
    pinhole, distortion = read_calibration(_calib(tmp_path, FR1 + "\n"))
    assert pinhole == (517.3, 516.5, 318.6, 255.3)
    assert distortion == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)


@pytest.mark.parametrize("n", [4 + 8, 4 + 12, 4 + 14])
def test_longer_opencv_models(n: int) -> None:
    pinhole, distortion = split_calibration([500.0, 500.0, 320.0, 240.0] + [0.01] * (n - 4), "x")
    assert len(pinhole) == 4 and len(distortion) == n - 4


@pytest.mark.parametrize("n", [1, 3, 5, 6, 7, 10, 11, 13, 15, 17, 19])
def test_wrong_count_is_a_calibration_error(tmp_path: Path, n: int) -> None:
    text = " ".join(["300"] * min(n, 4) + ["0.01"] * max(n - 4, 0)) + "\n"
    with pytest.raises(CalibrationError, match=rf"calibration\.txt:1: expected 4 values 'fx fy cx cy', or 8, 9, 12, "
                                               rf"16 or 18 values.*got {n} values$"):
        read_calibration(_calib(tmp_path, text))


def test_config_intrinsics_take_the_same_values() -> None:
    cfg = load_dataclass(Config, None, ["dataset.intrinsics=[" + FR1.replace(" ", ",") + "]"])
    assert cfg.dataset.intrinsics == [float(v) for v in FR1.split()]
    assert load_dataclass(Config, None, ["dataset.intrinsics=[1, 2, 3, 4]"]).dataset.intrinsics == [1, 2, 3, 4]


@pytest.mark.parametrize("n", [3, 6, 7, 19])
def test_config_intrinsics_wrong_count(n: int) -> None:
    with pytest.raises(ConfigError, match=r"dataset\.intrinsics must have 4 values 'fx fy cx cy', or 8, 9, 12, 16"):
        load_dataclass(Config, None, ["dataset.intrinsics=[" + ",".join(["1"] * n) + "]"])
    with pytest.raises(ValueError, match="dataset.intrinsics must have"):
        DatasetConfig(intrinsics=[1.0] * n)
