"""Any readable sequence written as a TUM RGB-D folder, for other tools (`cemslam convert`).

Colour files are copied byte for byte (a bag's colour messages written as PNG; distorted as recorded: the distortion
goes into ``calibration.txt``), depth
is written as TUM's 16-bit PNG at 5000 units per metre: exact for millimetre and TUM depth alike. A depth beyond
what 16 bits hold there (13.1 m) becomes "no reading", counted in the result. Ground truth, when the input has
it, becomes ``groundtruth.txt``.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cemslam.errors import DatasetError
from cemslam.geometry.trajectory import write_tum
from cemslam.io.layouts import LAYOUTS, detect_format, open_sequence
from cemslam.io.tum import DatasetConfig

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 5000.0
"""Units per metre of the written depth PNGs (TUM's)."""


@dataclass
class ConversionResult:
    """What `convert_to_tum` wrote: ``frames``, ``layout`` (of the input), ``groundtruth`` (written or not) and
    ``depth_clipped`` (pixels beyond 16 bits, written as no reading)."""

    frames: int
    layout: str
    groundtruth: bool
    depth_clipped: int


def convert_to_tum(root: Path | str, out: Path | str, config: DatasetConfig | None = None,
                   progress: Callable[[int], Any] | None = None) -> ConversionResult:
    """Write the sequence at ``root`` (any layout `cemslam.io.layouts` reads; ``config`` selects frames, format,
    camera) as a TUM folder ``out``, which must not exist or be empty.

    Args:
        progress: called with the number of frames, returns an object with ``update(n)`` and ``close()`` (tqdm).

    Raises:
        DatasetError: ``out`` holds files, or the input cannot be read.
    """
    root, out = Path(root), Path(out)
    config = config or DatasetConfig()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out}: exists and is not empty (convert writes a new folder)")
    layout = detect_format(root) if config.format == "auto" else config.format
    seq = open_sequence(root, config)
    (fx, fy, cx, cy), distortion = seq.calibration()
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    if not config.rgb_only:
        (out / "depth").mkdir(exist_ok=True)
    rgb_lines, depth_lines = [], []
    clipped = 0
    bar = progress(len(seq)) if progress is not None else None
    for i in range(len(seq)):
        t = float(seq.timestamps_s[i])
        src = seq.rgb_path(i)
        if src.is_file():  # (a file: copied as it is)
            rgb_name = f"rgb/{t:.6f}{src.suffix.lower()}"
            shutil.copyfile(src, out / rgb_name)
        else:  # (a message: written as PNG, lossless)
            rgb_name = f"rgb/{t:.6f}.png"
            if not cv2.imwrite(str(out / rgb_name), cv2.cvtColor(seq.stored_rgb(i), cv2.COLOR_RGB2BGR)):
                raise DatasetError(f"{out / rgb_name}: cannot write")
        rgb_lines.append(f"{t:.6f} {rgb_name}")
        if not config.rgb_only:
            td = float(seq.depth_timestamps_s[i])
            units = np.rint(seq.stored_depth_m(i).astype(np.float64) * TUM_DEPTH_SCALE)
            over = units > 65535
            clipped += int(np.count_nonzero(over))
            depth_name = f"depth/{td:.6f}.png"
            if not cv2.imwrite(str(out / depth_name), np.where(over, 0, units).astype(np.uint16)):
                raise DatasetError(f"{out / depth_name}: cannot write")
            depth_lines.append(f"{td:.6f} {depth_name}")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    header = f"# converted by cemslam from the {LAYOUTS[layout]} {root}\n# timestamp filename\n"
    (out / "rgb.txt").write_text(header + "\n".join(rgb_lines) + "\n")
    if not config.rgb_only:
        (out / "depth.txt").write_text(header + "\n".join(depth_lines) + "\n")
    (out / "calibration.txt").write_text(" ".join(repr(float(v)) for v in (fx, fy, cx, cy, *distortion)) + "\n")
    gt = seq.groundtruth()
    if gt is not None:
        write_tum(out / "groundtruth.txt", gt)
    if clipped:
        log.warning("%s: %d depth pixels beyond %.1f m written as no reading", out, clipped, 65535 / TUM_DEPTH_SCALE)
    return ConversionResult(len(seq), layout, gt is not None, clipped)
