"""What a sequence path is, and its reader: a TUM RGB-D folder (`cemslam.io.tum`), a 7-Scenes sequence
(`cemslam.io.seven_scenes`) or a ROS bag (`cemslam.io.bag`). Every reader yields the same frames, so nothing after
it knows the layout."""

from __future__ import annotations

from pathlib import Path

from cemslam.errors import DatasetError
from cemslam.io.bag import BagSequence, is_bag
from cemslam.io.seven_scenes import SevenScenesSequence, colour_files
from cemslam.io.tum import DatasetConfig, TumSequence

LAYOUTS = {"tum": "TUM RGB-D folder", "7scenes": "7-Scenes sequence", "bag": "ROS bag"}
"""Layout names (``dataset.format``, ``--format``) and how they are said."""


def detect_format(root: Path) -> str:
    """``bag`` (a ``.bag`` file, a ROS 2 bag folder), ``tum`` (``rgb.txt``) or ``7scenes``
    (``frame-XXXXXX.color.png`` files) for the path ``root``.

    Raises:
        DatasetError: a missing folder, or one that is neither (the message says what each needs).
    """
    if is_bag(root):
        return "bag"
    if not root.is_dir():
        raise DatasetError(f"{root}: sequence folder not found")
    if (root / "rgb.txt").is_file():
        return "tum"
    if colour_files(root):
        return "7scenes"
    raise DatasetError(f"{root}: not a sequence folder this reads: a TUM RGB-D folder needs rgb.txt and depth.txt, "
                       "a 7-Scenes sequence frame-XXXXXX.color.png / .depth.png files, a ROS 2 bag metadata.yaml "
                       "(--format tum|7scenes|bag)")


def open_sequence(root: Path | str, config: DatasetConfig | None = None) -> TumSequence:
    """The reader of ``root`` for ``config.format`` (``auto``: `detect_format`)."""
    root = Path(root)
    config = config or DatasetConfig()
    fmt = detect_format(root) if config.format == "auto" else config.format
    if fmt == "bag":
        return BagSequence(root, config)
    return SevenScenesSequence(root, config) if fmt == "7scenes" else TumSequence(root, config)
