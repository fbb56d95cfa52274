"""What a sequence path is, and its reader: a TUM RGB-D folder (`cemslam.io.tum`), a 7-Scenes sequence
(`cemslam.io.seven_scenes`), a ScanNet export (`cemslam.io.scannet`), a Replica sequence (`cemslam.io.replica`) or
a ROS bag (`cemslam.io.bag`). Every reader yields the same frames, so nothing after
it knows the layout."""

from __future__ import annotations

from pathlib import Path

from cemslam.errors import DatasetError
from cemslam.io import replica, scannet, seven_scenes
from cemslam.io.bag import BagSequence, is_bag
from cemslam.io.tum import DatasetConfig, TumSequence

LAYOUTS = {"tum": "TUM RGB-D folder", "7scenes": "7-Scenes sequence", "scannet": "ScanNet export",
           "replica": "Replica (NICE-SLAM) sequence", "bag": "ROS bag"}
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
    if seven_scenes.colour_files(root):
        return "7scenes"
    if scannet.colour_files(root) and (root / "depth").is_dir():
        return "scannet"
    if replica.colour_files(root):
        return "replica"
    raise DatasetError(f"{root}: not a sequence folder this reads: a TUM RGB-D folder needs rgb.txt and depth.txt, "
                       "a 7-Scenes sequence frame-XXXXXX.color.png / .depth.png files, a ScanNet export color/ and "
                       "depth/, a Replica sequence results/frameXXXXXX.jpg, a ROS 2 bag metadata.yaml "
                       "(--format tum|7scenes|scannet|replica|bag)")


def open_sequence(root: Path | str, config: DatasetConfig | None = None) -> TumSequence:
    """The reader of ``root`` for ``config.format`` (``auto``: `detect_format`)."""
    root = Path(root)
    config = config or DatasetConfig()
    fmt = detect_format(root) if config.format == "auto" else config.format
    if fmt == "bag":
        return BagSequence(root, config)
    readers = {"7scenes": seven_scenes.SevenScenesSequence, "scannet": scannet.ScanNetSequence,
               "replica": replica.ReplicaSequence}
    return readers.get(fmt, TumSequence)(root, config)
