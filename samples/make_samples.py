"""Regenerate the bundled synthetic samples exactly: ``python samples/make_samples.py``.

``samples/synth_room/`` is `cemslam.synth.generate_sequence` with the default `SynthConfig` (60 frames,
320x240, JPEG colour, seed 0). Output is byte-identical for the same platform and library versions
(numpy, Open3D, OpenCV's libjpeg/libpng).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from cemslam.synth import SynthConfig, generate_sequence

SAMPLES_DIR = Path(__file__).resolve().parent


def make_samples(root: Path = SAMPLES_DIR) -> list[Path]:
    """Write every bundled sample under ``root`` (replacing existing ones).

    Args:
        root: folder holding the samples.

    Returns:
        The sequence folders written.
    """
    return [generate_sequence(root / "synth_room", SynthConfig(), overwrite=True)]


def main() -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=SAMPLES_DIR, help="output folder (default: samples/)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    make_samples(args.root)


if __name__ == "__main__":
    main()
