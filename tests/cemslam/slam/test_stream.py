"""prepared_stream: the same frames and flows with and without the prefetch thread; worker errors re-raised."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.config import load_config
from cemslam.frontend.resolution import shrink
from cemslam.io.tum import TumSequence
from cemslam.slam.frontends import colour_factor, make_odometry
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

    def frames(self, **kwargs):  # noqa: ANN001, ANN003, ANN202
        for k, f in enumerate(orig(self, **kwargs)):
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


def test_jpeg_colour_is_read_at_the_working_size(copy_sample: Callable[[Path, int], Path], tmp_path: Path) -> None:
    cfg = load_config(None, ["frontend.max_width=160"])
    seq = TumSequence(copy_sample(tmp_path / "jpg", 3), cfg.dataset)  # (its colour images are JPEG)
    factor = colour_factor(cfg, seq.intrinsics.width)
    assert factor == 2  # the 320-pixel sample at 160
    odometry, K = make_odometry(cfg), seq.intrinsics.as_array()
    small = list(prepared_stream(seq, odometry, K, 0, colour_factor=factor))
    full = list(prepared_stream(seq, odometry, K, 0))
    assert len(small) == len(full) == 3
    for k, ((f, _), (g, _)) in enumerate(zip(small, full, strict=True)):
        data = np.fromfile(seq.rgb_path(k), np.uint8)
        decoded = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_REDUCED_COLOR_2), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(f.rgb, decoded)
        np.testing.assert_array_equal(f.gray, cv2.cvtColor(decoded, cv2.COLOR_RGB2GRAY))
        whole = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(g.rgb, shrink(whole, 2, g.gray.shape))
        np.testing.assert_array_equal(f.depth_m, g.depth_m)
        assert np.abs(f.gray.astype(int) - g.gray.astype(int)).mean() < 2.0
