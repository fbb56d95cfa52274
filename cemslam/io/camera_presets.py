"""Calibrations of known cameras by name, and the TUM camera a folder names.

The presets are data files (`cemslam.io.cameras`, one ``calibration.txt`` line each): ``tum1``, ``tum2``, ``tum3``
(TUM RGB-D's Freiburg 1/2/3 cameras with their published distortion) and ``7scenes``. A TUM download carries no
``calibration.txt``, but its folder name (``rgbd_dataset_freiburg1_desk``) or the header of its ``rgb.txt``
(``# file: 'rgbd_dataset_freiburg1_desk.bag'``) names the camera: `guess_preset` reads that.
"""

from __future__ import annotations

import os
import re
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from cemslam.errors import CalibrationError

if TYPE_CHECKING:
    from cemslam.io.calibration import Calibration

_FREIBURG = re.compile(r"freiburg([123])", re.IGNORECASE)


def preset_names() -> list[str]:
    """The known camera names, sorted."""
    return sorted(p.name[:-4] for p in resources.files("cemslam.io.cameras").iterdir() if p.name.endswith(".txt"))


def read_preset(name: str) -> Calibration:
    """``((fx, fy, cx, cy), distortion)`` of camera ``name`` (one of `preset_names`).

    Raises:
        CalibrationError: an unknown name (the message lists the known ones).
    """
    from cemslam.io.calibration import read_calibration  # (NumPy: not for the CLI's start-up)

    if name not in preset_names():
        raise CalibrationError(f"unknown camera {name!r}: choose one of {', '.join(preset_names())}")
    with resources.as_file(resources.files("cemslam.io.cameras") / f"{name}.txt") as path:
        return read_calibration(Path(path))


def guess_preset(root: Path) -> tuple[str, str] | None:
    """The TUM camera (``tum1``/``tum2``/``tum3``) a sequence folder names, and where it says so: its name, then
    the comment lines at the top of its ``rgb.txt``; None when neither names one."""
    name = Path(os.path.abspath(root)).name  # (as given: a link's own name, "." made absolute)
    m = _FREIBURG.search(name)
    if m:
        return f"tum{m.group(1)}", f"the folder name {name!r}"
    try:
        with open(root / "rgb.txt", encoding="utf-8", errors="replace") as f:
            for line in f:
                if not line.startswith("#"):
                    break
                m = _FREIBURG.search(line)
                if m:
                    return f"tum{m.group(1)}", f"rgb.txt's header ({line.strip()[:80]!r})"
    except OSError:
        return None
    return None
