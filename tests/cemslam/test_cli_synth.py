"""``cemslam synth``: the hand-held options reach `SynthConfig`; a bad value is one line and exit 1."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cemslam.cli import main


def _recorded_config(folder: Path) -> dict:
    text = (folder / "README.txt").read_text()
    return json.loads(text[text.index("{"): text.rindex("}") + 1])


def test_hand_held_options(tmp_path: Path) -> None:
    out = tmp_path / "s"
    assert main(["synth", str(out), "--frames", "2", "--width", "32", "--height", "24", "--rot-speed", "40",
                 "--motion-freq", "0.3", "1.0", "--motion-blur", "0.5"]) == 0
    cfg = _recorded_config(out)
    assert cfg["mean_rot_speed_dps"] == 40.0 and cfg["exposure"] == 0.5 and cfg["motion_freq_hz"] == [0.3, 1.0]


def test_bad_exposure_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["synth", str(tmp_path / "s"), "--frames", "2", "--motion-blur", "2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exposure" in err[0], err
