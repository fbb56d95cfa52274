"""Tests of `cemslam.train.data`: frame ranges and `PairDataset` on a tiny generated sequence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cemslam.errors import DatasetError
from cemslam.geometry.lie import se3_inv
from cemslam.geometry.trajectory import read_tum
from cemslam.synth import SynthConfig, generate_sequence
from cemslam.train.data import PairDataset, check_ranges, resolve_range


def test_resolve_range_known_values() -> None:
    assert resolve_range([0.0, 0.75], "fraction", 60) == (0, 45)
    assert resolve_range([0.75, 1.0], "fraction", 61) == (46, 61)  # round(45.75) = 46
    assert resolve_range([10, 20], "frame", 60) == (10, 20)
    assert resolve_range([50, 90], "frame", 60) == (50, 60)  # clipped to the sequence
    assert resolve_range([70, 90], "frame", 60) == (60, 60)


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("data") / "seq", SynthConfig(width=32, height=24, n_frames=8))


def test_pairs_and_ground_truth(seq: Path) -> None:
    d = PairDataset([seq], 32, 24, [2, 7], "frame", [1, 3])
    assert d.ranges == [(2, 7)]
    assert d.pairs == [(0, i, i + 1) for i in range(2, 6)] + [(0, 2, 5), (0, 3, 6)]
    traj = read_tum(seq / "groundtruth.txt")
    item = d[4]  # pair (2, 5)
    assert (item["i"], item["j"], item["has_gt"], item["supervised"]) == (2, 5, True, False)
    T_cur_ref = se3_inv(traj.T_world_cam[5]) @ traj.T_world_cam[2]
    np.testing.assert_allclose(item["T_cur_ref"].double().numpy(), T_cur_ref, atol=1e-6)
    # Same resolution: intrinsics unchanged (fx fy cx cy of the 32x24 sequence).
    torch.testing.assert_close(item["intrinsics"], torch.tensor([29.25, 29.25, 16.0, 12.0]))


def test_resized_intrinsics(seq: Path) -> None:
    item = PairDataset([seq], 16, 12, [0, 4], "frame", [1])[0]
    assert item["rgb0"].shape == (3, 12, 16) and item["depth0"].shape == (1, 12, 16)
    # Half size: focal lengths halve, pixel centres map by (c + 0.5) / 2 - 0.5.
    torch.testing.assert_close(item["intrinsics"], torch.tensor([14.625, 14.625, 7.75, 5.75]))


def test_empty_range_is_an_error(seq: Path) -> None:
    with pytest.raises(DatasetError, match="no frame pairs"):
        PairDataset([seq], 32, 24, [6, 7], "frame", [2])
    with pytest.raises(DatasetError, match="no training data"):
        PairDataset([], 32, 24, [0, 1], "fraction")


def test_check_ranges() -> None:
    check_ranges("fraction", [0.0, 0.75], [0.75, 1.0])  # touching ends do not overlap
    check_ranges("frame", [0, 100], [100, 120])  # frame ranges may exceed 1
    with pytest.raises(ValueError, match=r"^train_range must be \[start, end\) with 0 <= start < end"):
        check_ranges("fraction", [0.5, 0.5], [0.75, 1.0])
    with pytest.raises(ValueError, match=r"^val_range must be .*\(<= 1 for fractions\), got \[0\.8, 1\.5\]$"):
        check_ranges("fraction", [0.0, 0.75], [0.8, 1.5])
    with pytest.raises(ValueError, match=r"^train_range \[0, 20\] and val_range \[10, 30\] overlap$"):
        check_ranges("frame", [0, 20], [10, 30])


def test_pairs_of_a_static_folder_say_so(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for d, seed in ((a, 0), (b, 1)):
        generate_sequence(d, SynthConfig(n_frames=3, width=64, height=48, seed=seed))
    ds = PairDataset([a, str(b)], 32, 24, [0.0, 1.0], static_dirs=[tmp_path / "x" / ".." / "b"])
    assert ds.static_scene == [False, True]
    assert {bool(ds[k]["static_scene"]) for k in range(len(ds)) if ds.pairs[k][0] == 1} == {True}
    assert {bool(ds[k]["static_scene"]) for k in range(len(ds)) if ds.pairs[k][0] == 0} == {False}
