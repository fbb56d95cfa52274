"""prepared_stream: the same frames and flows with and without the prefetch thread; worker errors re-raised."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.config import load_config
from cemslam.geometry.resolution import shrink
from cemslam.io.tum import TumSequence
from cemslam.slam.frontends import colour_factor, make_odometry
from cemslam.slam.stream import FLOW_THREAD, READ_THREAD, prepared_stream


def _stream(sample_dir: Path, prefetch: int, flow_thread: bool = False) -> tuple[list, list[int]]:
    """The first 4 prepared frames of ``sample_dir`` and the frame ids, prefetching ``prefetch`` ahead."""
    cfg = load_config(None, ["dataset.max_frames=4"])
    seq = TumSequence(sample_dir, cfg.dataset)
    ids: list[int] = []
    items = list(prepared_stream(seq, make_odometry(cfg), seq.intrinsics.as_array(), prefetch, frame_ids=ids,
                                 flow_thread=flow_thread))
    return items, ids


def _alive(*names: str) -> list[str]:
    return [t.name for t in threading.enumerate() if t.name in names and t.is_alive()]


@pytest.mark.parametrize(("prefetch", "flow_thread"), [(2, False), (2, True), (1, True), (0, True)])
def test_prefetch_gives_the_same_stream(sample_dir: Path, prefetch: int, flow_thread: bool) -> None:
    plain, ids = _stream(sample_dir, 0)
    ahead, ids_ahead = _stream(sample_dir, prefetch, flow_thread)
    assert ids == ids_ahead == [0, 1, 2, 3]
    assert [f.index for f, _ in plain] == [f.index for f, _ in ahead] == [0, 1, 2, 3]
    assert plain[0][1] is None and ahead[0][1] is None
    h, w = plain[0][0].gray.shape
    for (f, flow), (g, flow_g) in zip(plain[1:], ahead[1:], strict=True):
        assert flow.shape == (h, w, 2)
        np.testing.assert_array_equal(flow, flow_g)
        np.testing.assert_array_equal(f.depth_m, g.depth_m)
    assert not _alive(READ_THREAD, FLOW_THREAD)


def test_the_flow_runs_in_its_own_thread_behind_the_reading(sample_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cemslam.slam.stream as stream

    cfg = load_config(None, ["dataset.max_frames=4"])
    seq = TumSequence(sample_dir, cfg.dataset)
    threads: dict[str, set[str]] = {"prepare": set(), "flow": set()}
    make_flow = stream.make_flow

    def recording_flow(config):  # noqa: ANN001, ANN202
        flow = make_flow(config)

        def f(ref, cur):  # noqa: ANN001, ANN202
            threads["flow"].add(threading.current_thread().name)
            return flow(ref, cur)
        return f

    odometry = make_odometry(cfg)
    prepare = odometry.prepare

    def recording_prepare(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        threads["prepare"].add(threading.current_thread().name)
        return prepare(*args, **kwargs)

    monkeypatch.setattr(stream, "make_flow", recording_flow)
    monkeypatch.setattr(odometry, "prepare", recording_prepare)
    for flow_thread, expected in ((True, {"prepare": {READ_THREAD}, "flow": {FLOW_THREAD}}),
                                  (False, {"prepare": {READ_THREAD}, "flow": {READ_THREAD}})):
        threads = {"prepare": set(), "flow": set()}
        assert len(list(prepared_stream(seq, odometry, seq.intrinsics.as_array(), 2, flow_thread=flow_thread))) == 4
        assert threads == expected


@pytest.mark.parametrize("flow_thread", [False, True])
@pytest.mark.parametrize("where", ["frames", "flow"])
def test_worker_error_is_raised_in_order(sample_dir: Path, monkeypatch: pytest.MonkeyPatch, flow_thread: bool,
                                         where: str) -> None:
    import cemslam.slam.stream as stream

    cfg = load_config(None, ["dataset.max_frames=4"])
    seq = TumSequence(sample_dir, cfg.dataset)
    if where == "frames":  # reading frame 2 fails
        orig = TumSequence.frames

        def frames(self, **kwargs):  # noqa: ANN001, ANN003, ANN202
            for k, f in enumerate(orig(self, **kwargs)):
                if k == 2:
                    raise OSError("disk went away")
                yield f

        monkeypatch.setattr(TumSequence, "frames", frames)
    else:  # the flow into frame 2 fails
        make_flow = stream.make_flow

        def failing_flow(config):  # noqa: ANN001, ANN202
            flow = make_flow(config)

            def f(ref, cur):  # noqa: ANN001, ANN202
                if cur.index == 2:
                    raise OSError("disk went away")
                return flow(ref, cur)
            return f

        monkeypatch.setattr(stream, "make_flow", failing_flow)
    got = []
    with pytest.raises(OSError, match="disk went away"):
        for f, _ in prepared_stream(seq, make_odometry(cfg), seq.intrinsics.as_array(), 3, flow_thread=flow_thread):
            got.append(f.index)
    assert got == [0, 1]
    assert not _alive(READ_THREAD, FLOW_THREAD)


@pytest.mark.parametrize("flow_thread", [False, True])
def test_stopping_early_ends_the_workers(sample_dir: Path, flow_thread: bool) -> None:
    cfg = load_config(None, [])
    seq = TumSequence(sample_dir, cfg.dataset)
    it = prepared_stream(seq, make_odometry(cfg), seq.intrinsics.as_array(), 1, flow_thread=flow_thread)
    next(it)
    assert _alive(READ_THREAD, FLOW_THREAD)
    it.close()
    assert not _alive(READ_THREAD, FLOW_THREAD)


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
