"""Outputs: staged and moved into place together; a failure leaves an earlier run's files; partial saves."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cemslam.config import load_config
from cemslam.errors import OutputError
from cemslam.geometry.trajectory import read_tum
from cemslam.slam.outputs import (
    PARTIAL_FILES,
    check_outputs_writable,
    partial_on_error,
    publish,
    save_partial,
    staged_outputs,
)


def _hidden(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


def test_staged_outputs_are_moved_together(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.partial.json").write_text("{}")  # left by an earlier run that stopped early
    with staged_outputs(out) as stage:
        (stage / "a.txt").write_text("A")
        (stage / "b.txt").write_text("B")
        assert not (out / "a.txt").exists()  # nothing in place before the move
        files = publish(stage, out, ["a.txt", "b.txt"])
    assert files == [out / "a.txt", out / "b.txt"]
    assert (out / "a.txt").read_text() == "A" and (out / "b.txt").read_text() == "B"
    assert not (out / "report.partial.json").exists()
    assert _hidden(out) == []  # the staging folder is gone


def test_a_failure_leaves_the_earlier_files_and_nothing_half_written(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old A")
    with pytest.raises(OutputError, match=r"cannot write the outputs \(boom\)"):
        with staged_outputs(out) as stage:
            (stage / "a.txt").write_text("new A")
            raise OSError("boom")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    assert (out / "a.txt").read_text() == "old A"


def test_other_errors_pass_through_and_the_stage_is_removed(tmp_path: Path) -> None:
    with pytest.raises(KeyError):
        with staged_outputs(tmp_path) as stage:
            (stage / "x").write_text("x")
            raise KeyError("x")
    assert list(tmp_path.iterdir()) == []


def test_check_outputs_writable(tmp_path: Path) -> None:
    check_outputs_writable(tmp_path / "new" / "out", tmp_path / "maps" / "map.ply")
    assert (tmp_path / "new" / "out").is_dir() and _hidden(tmp_path / "new" / "out") == []
    assert (tmp_path / "maps").is_dir()
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OutputError, match="cannot write to the output folder"):
        check_outputs_writable(blocker, None)
    with pytest.raises(OutputError, match="map's folder"):
        check_outputs_writable(tmp_path / "out2", blocker / "map.ply")
    (tmp_path / "adir.ply").mkdir()
    with pytest.raises(OutputError, match="choose another --map"):
        check_outputs_writable(tmp_path / "out3", tmp_path / "adir.ply")


class _Seq:
    """The part of `TumSequence` that `save_partial` reads."""

    def __init__(self, root: Path, n: int) -> None:
        self.root, self.n, self.skipped = root, n, [{"frame": 2, "reason": "empty depth file"}]

    def __len__(self) -> int:
        return self.n


def _tracker(k: int) -> SimpleNamespace:
    """``k`` tracked frames moving 0.1 m along x per frame (raw) and 0.2 m (online estimate)."""
    def poses(step: float) -> list[np.ndarray]:
        out = []
        for i in range(k):
            T = np.eye(4)
            T[0, 3] = step * i
            out.append(T)
        return out

    return SimpleNamespace(timestamps_s=[1.0 + 0.5 * i for i in range(k)], T_world_cam_raw=poses(0.1),
                           T_world_cam_est=poses(0.2), gaps=[], config=load_config(None, []))


def test_save_partial(tmp_path: Path) -> None:
    error = RuntimeError("boom")
    frame_ids = [0, 1, 3, 4]  # sequence frame 2 was skipped
    save_partial(tmp_path, _Seq(tmp_path / "seq", 10), _tracker(4), frame_ids, error)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(PARTIAL_FILES)
    raw = read_tum(tmp_path / "trajectory_raw.partial.tum")
    online = read_tum(tmp_path / "trajectory_online.partial.tum")
    np.testing.assert_allclose(raw.T_world_cam[:, 0, 3], [0.0, 0.1, 0.2, 0.3], atol=1e-9)
    np.testing.assert_allclose(online.T_world_cam[:, 0, 3], [0.0, 0.2, 0.4, 0.6], atol=1e-9)
    np.testing.assert_allclose(raw.timestamps_s, [1.0, 1.5, 2.0, 2.5])
    assert "PARTIAL run, stopped after 4 of 10 frames: RuntimeError: boom" in \
        (tmp_path / "trajectory_raw.partial.tum").read_text().splitlines()[0]
    info = json.loads((tmp_path / "report.partial.json").read_text())
    assert (info["reason"], info["frames_tracked"], info["last_frame"], info["last_timestamp_s"]) == \
        ("RuntimeError: boom", 4, 4, 2.5)
    assert info["skipped_frames"] == [{"frame": 2, "reason": "empty depth file"}]
    assert set(info["files"]) == set(PARTIAL_FILES)
    assert error.partial_message == (f"stopped at frame 4 (4 of 10 frames tracked); partial trajectory saved to "
                                     f"{tmp_path / 'trajectory_raw.partial.tum'}")
    assert error.__notes__ == [f"cemslam: {error.partial_message}"]


def test_save_partial_before_any_frame(tmp_path: Path) -> None:
    error = KeyboardInterrupt()
    save_partial(tmp_path, _Seq(tmp_path / "seq", 10), _tracker(0), [], error)
    assert [p.name for p in tmp_path.iterdir()] == ["report.partial.json"]
    info = json.loads((tmp_path / "report.partial.json").read_text())
    assert (info["reason"], info["frames_tracked"], info["last_frame"]) == ("interrupted (Ctrl-C)", 0, None)
    assert list(info["files"]) == ["report.partial.json"]
    assert error.partial_message == f"stopped before any frame was tracked; see {tmp_path / 'report.partial.json'}"


def test_save_partial_never_raises(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    error = RuntimeError("boom")
    save_partial(blocker, _Seq(tmp_path, 3), _tracker(2), [0, 1], error)  # cannot write there: logged only
    assert not hasattr(error, "partial_message")


def test_partial_on_error_saves_and_re_raises(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="stop") as e:
        with partial_on_error(tmp_path, _Seq(tmp_path / "seq", 5), _tracker(3), [0, 1, 2]):
            raise ValueError("stop")
    assert "3 of 5 frames tracked" in e.value.partial_message
    assert (tmp_path / "trajectory_online.partial.tum").exists()
    with partial_on_error(tmp_path / "none", _Seq(tmp_path, 5), _tracker(3), [0, 1, 2]):
        pass
    assert not (tmp_path / "none").exists()
