"""Known cameras by name, and the TUM camera a folder names."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from cemslam.cli import main
from cemslam.errors import CalibrationError
from cemslam.io.camera_presets import guess_preset, preset_names, read_preset
from cemslam.io.tum import DatasetConfig, TumSequence
from cemslam.synth import SynthConfig, generate_sequence


def test_presets_hold_the_published_calibrations() -> None:
    assert preset_names() == ["7scenes", "replica", "tum1", "tum2", "tum3"]
    assert read_preset("tum1") == ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    assert read_preset("tum2") == ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172))
    assert read_preset("tum3") == ((535.4, 539.2, 320.1, 247.6), ())
    assert read_preset("7scenes") == ((585.0, 585.0, 320.0, 240.0), ())
    with pytest.raises(CalibrationError, match="unknown camera 'kinect': choose one of 7scenes, replica, tum1, tum2, tum3"):
        read_preset("kinect")


def test_guess_from_the_folder_name_or_the_rgb_list_header(tmp_path: Path) -> None:
    named = tmp_path / "rgbd_dataset_freiburg2_xyz"
    named.mkdir()
    assert guess_preset(named) == ("tum2", "the folder name 'rgbd_dataset_freiburg2_xyz'")
    other = tmp_path / "desk"
    other.mkdir()
    assert guess_preset(other) is None  # (no rgb.txt either)
    (other / "rgb.txt").write_text("# color images\n# file: 'rgbd_dataset_freiburg3_long_office_household.bag'\n"
                                   "# timestamp filename\n1.0 rgb/1.0.png\n")
    name, why = guess_preset(other)
    assert name == "tum3" and "rgb.txt" in why
    (other / "rgb.txt").write_text("# timestamp filename\n1.0 rgb/freiburg1.png\n")  # (not in the header)
    assert guess_preset(other) is None


def test_unknown_camera_in_the_config_is_a_field_error() -> None:
    with pytest.raises(ValueError, match="dataset.camera"):
        DatasetConfig(camera="kinect")


@pytest.fixture(scope="module")
def tum_download(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 640x480 sequence in TUM layout without calibration.txt, in a folder named like a TUM download."""
    seq = generate_sequence(tmp_path_factory.mktemp("dl") / "rgbd_dataset_freiburg3_synthetic",
                            SynthConfig(width=640, height=480, n_frames=4, seed=3))
    (seq / "calibration.txt").unlink()
    return seq


def test_a_tum_download_gets_its_camera_with_one_warning(tum_download: Path,
                                                         caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="cemslam.io.tum"):
        seq = TumSequence(tum_download)
        K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == (535.4, 539.2, 320.1, 247.6)
    assert seq.calibration_source.startswith("camera 'tum3' (from the folder name")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "Freiburg 3" in warnings[0] and "--intrinsics" in warnings[0]


def test_calibration_txt_and_explicit_choices_take_precedence(tum_download: Path, tmp_path: Path) -> None:
    seq = TumSequence(tum_download, DatasetConfig(camera="tum1"))
    assert seq.calibration()[0] == (517.3, 516.5, 318.6, 255.3) and seq.calibration_source == "camera 'tum1'"
    seq = TumSequence(tum_download, DatasetConfig(camera="tum1", intrinsics=[500.0, 500.0, 320.0, 240.0]))
    assert seq.calibration() == ((500.0, 500.0, 320.0, 240.0), ())
    plain = tmp_path / "plain"
    plain.symlink_to(tum_download, target_is_directory=True)  # (a name that says nothing)
    with pytest.raises(CalibrationError, match="--camera"):
        TumSequence(plain).calibration()


def test_cli_runs_a_tum_download_and_takes_camera(tum_download: Path, tmp_path: Path) -> None:
    assert main(["run", str(tum_download), "--out", str(tmp_path / "auto"), "-q", "--set", "output.plot=false"]) == 0
    assert main(["run", str(tum_download), "--out", str(tmp_path / "named"), "-q", "--camera", "7scenes",
                 "--set", "output.plot=false"]) == 0
    assert 'camera = "7scenes"' in (tmp_path / "named" / "config.toml").read_text()
