"""Bad input to the TUM reader: one clear error per case (fatal) or a logged skip (per-frame problems).

Also property-based tests (hypothesis): random text or bytes given to the list-file, calibration and
TUM-trajectory parsers either parse or raise a `CemslamError`, never another exception.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cemslam.errors import CalibrationError, CemslamError, DatasetError, FrameReadError, TrajectoryError
from cemslam.geometry.trajectory import read_tum
from cemslam.io.tum import DatasetConfig, TumSequence, read_calibration, read_list_file

W, H = 8, 6
T0 = 1305031102.0


def _make_sequence(root: Path, n: int = 6, ext: str = "png") -> Path:
    """A valid ``n``-frame TUM folder of W x H images; depth stamps +5 ms after rgb."""
    rng = np.random.default_rng(0)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = ["# rgb"], ["# depth"]
    for i in range(n):
        t = T0 + 0.1 * i
        rgb_name, depth_name = f"rgb/{i:03d}.{ext}", f"depth/{i:03d}.png"
        assert cv2.imwrite(str(root / rgb_name), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        assert cv2.imwrite(str(root / depth_name), rng.integers(2500, 20000, (H, W)).astype(np.uint16))
        rgb_lines.append(f"{t:.6f} {rgb_name}")
        depth_lines.append(f"{t + 0.005:.6f} {depth_name}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "calibration.txt").write_text("4.0 4.5 3.5 2.5\n")
    return root


@pytest.fixture
def seq_dir(tmp_path: Path) -> Path:
    return _make_sequence(tmp_path / "seq")


def _one_line(e: pytest.ExceptionInfo[BaseException]) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# --------------------------------------------------------------------------------------------------
# List files


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt"])
def test_missing_list_file_says_what_is_needed(seq_dir: Path, name: str) -> None:
    (seq_dir / name).unlink()
    with pytest.raises(DatasetError) as e:
        TumSequence(seq_dir)
    msg = _one_line(e)
    assert name in msg and "file not found" in msg and "timestamp filename" in msg


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt"])
@pytest.mark.parametrize("content", [b"", b"\n\n   \n", b"# only a comment\n"])
def test_empty_list_file(seq_dir: Path, name: str, content: bytes) -> None:
    (seq_dir / name).write_bytes(content)
    with pytest.raises(DatasetError, match=rf"{name}: no entries") as e:
        TumSequence(seq_dir)
    _one_line(e)


def test_binary_list_file(seq_dir: Path) -> None:
    """A list file that is not text (e.g. an image renamed) gives one line, not a UnicodeDecodeError."""
    (seq_dir / "rgb.txt").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00garbage")
    with pytest.raises(DatasetError, match=r"rgb\.txt: not a text file"):
        TumSequence(seq_dir)


def test_list_path_is_a_folder(seq_dir: Path) -> None:
    (seq_dir / "depth.txt").unlink()
    (seq_dir / "depth.txt").mkdir()
    with pytest.raises(DatasetError, match=r"depth\.txt: file not found"):
        TumSequence(seq_dir)


@pytest.mark.parametrize(
    ("line", "pattern"),
    [
        ("1305031102.55", r"rgb\.txt:3: expected 'timestamp filename', got '1305031102.55'"),
        ("abc rgb/x.png", r"rgb\.txt:3: bad timestamp 'abc'"),
        ("nan rgb/x.png", r"rgb\.txt:3: timestamp 'nan' is not a finite number"),
        ("inf rgb/x.png", r"rgb\.txt:3: timestamp 'inf' is not a finite number"),
        ("x" * 500, r"rgb\.txt:3: expected 'timestamp filename', got 'x{60}\.\.\.'"),
    ],
)
def test_garbled_line_names_file_and_line(seq_dir: Path, line: str, pattern: str) -> None:
    lines = (seq_dir / "rgb.txt").read_text().splitlines()
    lines.insert(2, line)  # line 3 (the comment is line 1)
    (seq_dir / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=pattern) as e:
        TumSequence(seq_dir)
    assert len(_one_line(e)) < 200


def test_duplicate_timestamp(seq_dir: Path) -> None:
    lines = (seq_dir / "depth.txt").read_text().splitlines()
    lines.insert(3, lines[2].split()[0] + " depth/001.png")  # line 4 repeats line 3's stamp
    (seq_dir / "depth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"depth\.txt:4: timestamp \S+ repeats line 3; .*remove the duplicate"):
        TumSequence(seq_dir)


def test_non_monotonic_timestamps(seq_dir: Path) -> None:
    lines = (seq_dir / "rgb.txt").read_text().splitlines()
    lines[3], lines[4] = lines[4], lines[3]  # lines 4 and 5 swapped
    (seq_dir / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:5: timestamp \S+ is earlier than \S+ on line 4; .*sorted by time"):
        TumSequence(seq_dir)


def test_no_matches_says_the_window(seq_dir: Path) -> None:
    lines = [ln for ln in (seq_dir / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    (seq_dir / "depth.txt").write_text("\n".join(f"{float(ln.split()[0]) + 5:.6f} {ln.split()[1]}" for ln in lines))
    with pytest.raises(DatasetError, match=r"no rgb.txt/depth.txt timestamps match within 0.02 s"):
        TumSequence(seq_dir)


# --------------------------------------------------------------------------------------------------
# Images: per-frame problems are FrameReadErrors; frames() skips them with a warning


def _truncate(path: Path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize(("ext", "kind"), [("png", "PNG"), ("jpg", "JPEG")])
def test_truncated_colour_image(tmp_path: Path, ext: str, kind: str) -> None:
    root = _make_sequence(tmp_path / "s", ext=ext)
    bad = root / f"rgb/002.{ext}"
    _truncate(bad)
    seq = TumSequence(root)
    with pytest.raises(FrameReadError, match=rf"frame 2: .*002\.{ext}: truncated {kind}") as e:
        seq.frame(2)
    assert e.value.frame == 2


def test_truncated_depth_png(seq_dir: Path) -> None:
    _truncate(seq_dir / "depth/003.png", 0.9)
    with pytest.raises(FrameReadError, match=r"frame 3: .*003\.png: truncated PNG"):
        TumSequence(seq_dir).frame(3)


@pytest.mark.parametrize("content", [b"", b"not an image at all"])
def test_empty_or_garbage_image(seq_dir: Path, content: bytes) -> None:
    (seq_dir / "rgb/001.png").write_bytes(content)
    with pytest.raises(FrameReadError, match=r"frame 1: .*001\.png: (empty image file|cannot read image)"):
        TumSequence(seq_dir).frame(1)


def test_bad_frame_is_skipped_with_a_warning(seq_dir: Path, caplog: pytest.LogCaptureFixture) -> None:
    """frames() skips a bad frame mid-sequence, logs it, and lists it in ``skipped``; indices stay positions."""
    _truncate(seq_dir / "rgb/002.png")
    (seq_dir / "depth/004.png").write_bytes(b"junk")
    seq = TumSequence(seq_dir)
    with caplog.at_level(logging.WARNING, logger="cemslam.io.tum"):
        frames = list(seq.frames())
    assert [f.index for f in frames] == [0, 1, 3, 5]
    assert [s["frame"] for s in seq.skipped] == [2, 4]
    assert "002.png: truncated PNG" in seq.skipped[0]["reason"]
    assert seq.skipped[1]["timestamp_s"] == pytest.approx(T0 + 0.4)
    assert sum("skipping frame" in r.message for r in caplog.records) == 2
    with pytest.raises(FrameReadError, match="002.png"):
        list(seq.frames(skip_bad=False))
    with pytest.raises(FrameReadError, match="002.png"):
        list(TumSequence(seq_dir, DatasetConfig(skip_bad_frames=False)).frames())


def test_too_many_bad_frames_in_a_row_is_fatal(seq_dir: Path) -> None:
    for i in (1, 2, 3):
        (seq_dir / f"depth/{i:03d}.png").unlink()
    seq = TumSequence(seq_dir, DatasetConfig(max_consecutive_bad_frames=3))
    with pytest.raises(DatasetError, match=r"frames 1-3: 3 bad frames in a row, stopping \(last: frame 3: .*003\.png: "
                                           r"depth file not found\)") as e:
        list(seq.frames())
    assert not isinstance(e.value, FrameReadError)  # fatal, not skippable
    _one_line(e)
    assert len(list(TumSequence(seq_dir, DatasetConfig(max_consecutive_bad_frames=4)).frames())) == 3


def test_resolution_change_mid_sequence(seq_dir: Path) -> None:
    """From frame 3 on the images are larger: each is a bad frame, and the stretch stops the run."""
    for i in (3, 4, 5):
        assert cv2.imwrite(str(seq_dir / f"rgb/{i:03d}.png"), np.zeros((2 * H, 2 * W, 3), np.uint8))
        assert cv2.imwrite(str(seq_dir / f"depth/{i:03d}.png"), np.ones((2 * H, 2 * W), np.uint16))
    seq = TumSequence(seq_dir, DatasetConfig(max_consecutive_bad_frames=3))
    with pytest.raises(FrameReadError, match=rf"frame 3: .*003\.png: image is {2 * W}x{2 * H}, the sequence is {W}x{H}"):
        seq.frame(3)
    with pytest.raises(DatasetError, match=r"frames 3-5: 3 bad frames in a row.*one resolution"):
        list(seq.frames())


def test_colour_depth_size_mismatch_is_a_bad_frame(seq_dir: Path) -> None:
    assert cv2.imwrite(str(seq_dir / "depth/002.png"), np.ones((H, W + 2), np.uint16))
    seq = TumSequence(seq_dir)
    with pytest.raises(FrameReadError, match=rf"frame 2: .*002\.png: depth is {W + 2}x{H} but its colour image "
                                             rf"002\.png is {W}x{H}.*registered"):
        seq.frame(2)
    assert [f.index for f in seq.frames()] == [0, 1, 3, 4, 5]


def test_unreadable_first_frame_intrinsics_from_the_next(seq_dir: Path) -> None:
    (seq_dir / "rgb/000.png").write_bytes(b"junk")
    seq = TumSequence(seq_dir)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (W, H)
    assert [f.index for f in seq.frames()] == [1, 2, 3, 4, 5]


def test_no_readable_colour_image_is_fatal(seq_dir: Path) -> None:
    for p in (seq_dir / "rgb").iterdir():
        p.write_bytes(b"junk")
    with pytest.raises(DatasetError, match=r"frame 0: .*cannot read image.*no readable colour image") as e:
        _ = TumSequence(seq_dir).intrinsics
    assert not isinstance(e.value, FrameReadError)


def test_all_zero_depth_is_read_not_an_error(seq_dir: Path) -> None:
    """A frame without any depth reading is valid input: the front end fails on it (tracking-loss path)."""
    assert cv2.imwrite(str(seq_dir / "depth/002.png"), np.zeros((H, W), np.uint16))
    fr = TumSequence(seq_dir).frame(2)
    assert fr.depth_m.shape == (H, W) and not fr.depth_m.any()


# --------------------------------------------------------------------------------------------------
# Intrinsics and calibration


@pytest.mark.parametrize(
    ("intrinsics", "pattern"),
    [
        ([math.nan, 4.0, 3.5, 2.5], "must be finite"),
        ([4.0, math.inf, 3.5, 2.5], "must be finite"),
        ([4.0, 4.0, math.nan, 2.5], "must be finite"),
        ([-4.0, 4.0, 3.5, 2.5], "focal lengths must be > 0"),
        ([4.0, -1e-9, 3.5, 2.5], "focal lengths must be > 0"),
        ([4.0, 4.0, -3.5, 2.5], "principal point"),
    ],
)
def test_nan_or_negative_intrinsics(seq_dir: Path, intrinsics: list[float], pattern: str) -> None:
    seq = TumSequence(seq_dir, DatasetConfig(intrinsics=intrinsics))
    with pytest.raises(CalibrationError, match=rf"dataset\.intrinsics: .*{pattern}") as e:
        seq.frame(0)
    _one_line(e)


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("4.0 4.5\n", r"calibration\.txt:1: expected 4 values 'fx fy cx cy'.*got 2 values"),
        (" ".join(["1.0"] * 19) + "\n", r"calibration\.txt:1: expected 4 values.*got 19 values"),
        (" ".join(["1.0"] * 6) + "\n", r"calibration\.txt:1: expected 4 values.*8, 9, 12, 16 or 18.*got 6 values"),
        ("585 0 320\n0 585 240\n0 0 1\n", r"calibration\.txt:1: .*3x3 camera matrix.*'585 585 320 240'"),
        ("585 0 320 0 585 240 0 0 1\n", r"calibration\.txt:1: .*3x3 camera matrix.*'585 585 320 240'"),
        ("nan 4.5 3.5 2.5\n", r"calibration\.txt: intrinsics must be finite"),
        ("-4 4.5 3.5 2.5\n", r"calibration\.txt: focal lengths must be > 0"),
    ],
)
def test_calibration_wrong_values(seq_dir: Path, text: str, pattern: str) -> None:
    (seq_dir / "calibration.txt").write_text(text)
    with pytest.raises(CalibrationError, match=pattern) as e:
        _ = TumSequence(seq_dir).intrinsics
    _one_line(e)


def test_binary_calibration_file(tmp_path: Path) -> None:
    p = tmp_path / "calibration.txt"
    p.write_bytes(b"\xff\xd8\xff\xe0 a jpeg")
    with pytest.raises(CalibrationError, match="not a text file"):
        read_calibration(p)


@pytest.mark.parametrize("kwargs", [{"depth_scale": math.nan}, {"depth_scale": math.inf},
                                    {"max_time_diff_s": math.nan}, {"max_consecutive_bad_frames": 0}])
def test_dataset_config_rejects(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        DatasetConfig(**kwargs)


# --------------------------------------------------------------------------------------------------
# Property-based: the parsers never fail with anything but a CemslamError

_SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
# Text made of the characters that matter to the parsers (digits, signs, separators, comments, newlines)
# plus arbitrary unicode.
_TOKENS = st.sampled_from(["0", "1", "-", "+", ".", "e", "E", "nan", "inf", " ", "\t", ",", "#", "\n", "\r",
                           "rgb/a.png", "1e308", "1e-320", "x"])
_TEXT = st.one_of(st.text(max_size=200), st.lists(_TOKENS, max_size=80).map("".join))
_BYTES = st.binary(max_size=200)


def _write(tmp_path: Path, name: str, content: str | bytes) -> Path:
    p = tmp_path / name
    if isinstance(content, str):
        p.write_text(content, encoding="utf-8")
    else:
        p.write_bytes(content)
    return p


@_SETTINGS
@given(content=st.one_of(_TEXT, _BYTES))
def test_list_file_parses_or_raises_dataset_error(tmp_path: Path, content: str | bytes) -> None:
    p = _write(tmp_path, "rgb.txt", content)
    try:
        stamps, names = read_list_file(p)
    except DatasetError as e:
        assert str(e).startswith(str(p)) and "\n" not in str(e)
        return
    assert len(stamps) == len(names) > 0
    assert np.all(np.isfinite(stamps)) and np.all(np.diff(stamps) > 0)


@_SETTINGS
@given(content=st.one_of(_TEXT, _BYTES))
def test_calibration_parses_or_raises_calibration_error(tmp_path: Path, content: str | bytes) -> None:
    p = _write(tmp_path, "calibration.txt", content)
    try:
        pinhole, distortion = read_calibration(p)
    except CalibrationError as e:
        assert str(e).startswith(str(p)) and "\n" not in str(e)
        return
    assert len(pinhole) == 4 and len(distortion) in (0, 4, 5, 8, 12, 14)


@_SETTINGS
@given(content=st.one_of(_TEXT, _BYTES,
                         st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=7, max_size=9)
                                  .map(lambda v: " ".join(repr(x) for x in v)), max_size=5).map("\n".join)))
def test_tum_reader_parses_or_raises_trajectory_error(tmp_path: Path, content: str | bytes) -> None:
    p = _write(tmp_path, "traj.tum", content)
    try:
        traj = read_tum(p)
    except TrajectoryError as e:
        assert "\n" not in str(e)
        return
    assert len(traj) > 0 and np.all(np.isfinite(traj.T_world_cam))
    R = traj.T_world_cam[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)


def test_errors_derive_from_cemslam_error() -> None:
    assert issubclass(FrameReadError, DatasetError) and issubclass(DatasetError, CemslamError)
