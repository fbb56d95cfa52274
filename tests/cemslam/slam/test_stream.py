"""prepared_stream: the same frames and flows with and without the prefetch thread; worker errors re-raised."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from cemslam.config import load_config
from cemslam.io.tum import TumSequence
from cemslam.slam.frontends import make_odometry
from cemslam.slam.stream import prepared_stream


def _stream(sample_dir: Path, prefetch: int) -> tuple[list, list[int]]:
    """The first 4 prepared frames of ``sample_dir`` and the frame ids, prefetching ``prefetch`` ahead."""
    cfg = load_config(None, ["dataset.max_frames=4"])
    seq = TumSequence(sample_dir, cfg.dataset)
    ids: list[int] = []
    items = list(prepared_stream(seq, make_odometry(cfg), seq.intrinsics.as_array(), prefetch, frame_ids=ids))
    return items, ids


def test_prefetch_gives_the_same_stream(sample_dir: Path) -> None:
    plain, ids = _stream(sample_dir, 0)
    ahead, ids_ahead = _stream(sample_dir, 2)
    assert ids == ids_ahead == [0, 1, 2, 3]
    assert [f.index for f, _ in plain] == [0, 1, 2, 3]
    assert plain[0][1] is None
    h, w = plain[0][0].gray.shape
    for (f, flow), (g, flow_g) in zip(plain[1:], ahead[1:], strict=True):
        assert flow.shape == (h, w, 2)
        np.testing.assert_array_equal(flow, flow_g)
        np.testing.assert_array_equal(f.depth_m, g.depth_m)


def test_worker_error_is_raised_in_order(sample_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_config(None, ["dataset.max_frames=4"])
    seq = TumSequence(sample_dir, cfg.dataset)
    orig = TumSequence.frames

    def frames(self):  # noqa: ANN001, ANN202
        for k, f in enumerate(orig(self)):
            if k == 2:
                raise OSError("disk went away")
            yield f

    monkeypatch.setattr(TumSequence, "frames", frames)
    got = []
    with pytest.raises(OSError, match="disk went away"):
        for f, _ in prepared_stream(seq, make_odometry(cfg), seq.intrinsics.as_array(), 3):
            got.append(f.index)
    assert got == [0, 1]


def test_stopping_early_ends_the_worker(sample_dir: Path) -> None:
    cfg = load_config(None, [])
    seq = TumSequence(sample_dir, cfg.dataset)
    it = prepared_stream(seq, make_odometry(cfg), seq.intrinsics.as_array(), 1)
    next(it)
    it.close()
    assert not [t for t in threading.enumerate() if t.name == "cemslam-prefetch" and t.is_alive()]
