"""Tests for cemslam.io.tum: tiny TUM folders built in tmp_path, bad input, and the shared 7-Scenes sequence."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.errors import CalibrationError, CemslamError, DatasetError
from cemslam.io.tum import DatasetConfig, Intrinsics, TumSequence, read_calibration, read_list_file

W, H = 8, 6
N_FRAMES = 5
T0 = 1305031102.0


def _rgb_image(i: int) -> np.ndarray:
    """Deterministic (H, W, 3) uint8 RGB test image number ``i``."""
    rng = np.random.default_rng(100 + i)
    return rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)


def _depth_raw(i: int) -> np.ndarray:
    """Deterministic (H, W) uint16 depth image number ``i`` (raw units, some zeros)."""
    rng = np.random.default_rng(200 + i)
    d = rng.integers(2500, 20000, size=(H, W)).astype(np.uint16)
    d[0, 0] = 0
    return d


def _make_sequence(root: Path, n: int = N_FRAMES, ext: str = "png", calibration: str | None = "4.0 4.5 3.5 2.5\n") -> Path:
    """Write a TUM folder with ``n`` frames; depth timestamps are offset by +5 ms from rgb."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps"]
    for i in range(n):
        t = T0 + 0.1 * i
        rgb_name = f"rgb/{t:.6f}.{ext}"
        depth_name = f"depth/{t + 0.005:.6f}.png"
        assert cv2.imwrite(str(root / rgb_name), _rgb_image(i)[..., ::-1].copy())
        assert cv2.imwrite(str(root / depth_name), _depth_raw(i))
        rgb_lines.append(f"{t:.6f} {rgb_name}")
        depth_lines.append(f"{t + 0.005:.6f} {depth_name}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n\n")
    if calibration is not None:
        (root / "calibration.txt").write_text(calibration)
    return root


@pytest.fixture
def seq_dir(tmp_path: Path) -> Path:
    """A valid 5-frame PNG sequence."""
    return _make_sequence(tmp_path / "seq")


# --------------------------------------------------------------------------------------------------
# Valid sequences


def test_association_count_and_timestamps(seq_dir: Path) -> None:
    """All 5 frames associate; rgb and depth timestamps are kept."""
    seq = TumSequence(seq_dir)
    assert len(seq) == N_FRAMES
    np.testing.assert_allclose(seq.timestamps_s, T0 + 0.1 * np.arange(N_FRAMES), atol=1e-6)
    np.testing.assert_allclose(seq.depth_timestamps_s - seq.timestamps_s, 0.005, atol=1e-6)
    assert seq.groundtruth_path is None


def test_extra_unmatched_entries(seq_dir: Path) -> None:
    """An rgb entry with no depth partner is dropped from the association."""
    with (seq_dir / "rgb.txt").open("a") as f:
        f.write(f"{T0 + 50.0:.6f} rgb/none.png\n")
    assert len(TumSequence(seq_dir)) == N_FRAMES


def test_frame_contents(seq_dir: Path) -> None:
    """RGB order, uint8, depth float32 metres = value / 5000, zeros preserved."""
    seq = TumSequence(seq_dir)
    for i in (0, 3):
        fr = seq.frame(i)
        assert fr.index == i
        assert fr.timestamp_s == pytest.approx(T0 + 0.1 * i, abs=1e-6)
        assert fr.rgb.dtype == np.uint8 and fr.rgb.shape == (H, W, 3)
        np.testing.assert_array_equal(fr.rgb, _rgb_image(i))
        assert fr.depth_m.dtype == np.float32 and fr.depth_m.shape == (H, W)
        np.testing.assert_allclose(fr.depth_m, _depth_raw(i).astype(np.float64) / 5000.0, rtol=1e-6)
        assert fr.depth_m[0, 0] == 0.0
        assert fr.rgb_path == seq_dir / f"rgb/{T0 + 0.1 * i:.6f}.png"
        assert fr.depth_timestamp_s == pytest.approx(T0 + 0.1 * i + 0.005, abs=1e-6)  # (depth.txt's, 5 ms later)
    frames = list(seq)
    assert [f.index for f in frames] == list(range(N_FRAMES))


def test_depth_timestamp_none_when_captured_with_colour(copy_sample: Callable[[Path, int], Path], tmp_path: Path,
                                                         seq_dir: Path) -> None:
    """A frame whose depth has the colour's timestamp (and a colour-only frame) carries no depth capture time."""
    root = copy_sample(tmp_path / "s", 3)
    assert all(f.depth_timestamp_s is None for f in TumSequence(root).frames())
    assert TumSequence(seq_dir, DatasetConfig(rgb_only=True)).frame(0).depth_timestamp_s is None


def test_depth_scale_config(seq_dir: Path) -> None:
    """depth_scale divides the raw values."""
    fr = TumSequence(seq_dir, DatasetConfig(depth_scale=1000.0)).frame(1)
    np.testing.assert_allclose(fr.depth_m, _depth_raw(1) / 1000.0, rtol=1e-6)


def test_jpeg_rgb(tmp_path: Path) -> None:
    """JPEG colour frames are read too (lossy: compare loosely)."""
    seq = TumSequence(_make_sequence(tmp_path / "jpg", ext="jpg"))
    fr = seq.frame(0)
    assert fr.rgb.shape == (H, W, 3) and fr.rgb.dtype == np.uint8
    assert np.abs(fr.rgb.astype(int) - _rgb_image(0).astype(int)).mean() < 60


def test_intrinsics_from_calibration(seq_dir: Path) -> None:
    """calibration.txt gives fx fy cx cy; image size comes from the first frame."""
    K = TumSequence(seq_dir).intrinsics
    assert K == Intrinsics(4.0, 4.5, 3.5, 2.5, W, H)
    np.testing.assert_array_equal(K.as_array(), [4.0, 4.5, 3.5, 2.5])
    np.testing.assert_array_equal(K.matrix(), [[4.0, 0, 3.5], [0, 4.5, 2.5], [0, 0, 1]])
    assert TumSequence(seq_dir).frame(2).intrinsics == K


def test_intrinsics_override(seq_dir: Path) -> None:
    """DatasetConfig.intrinsics wins over calibration.txt (and makes the file unnecessary)."""
    (seq_dir / "calibration.txt").unlink()
    K = TumSequence(seq_dir, DatasetConfig(intrinsics=[5.0, 6.0, 1.0, 2.0])).intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (5.0, 6.0, 1.0, 2.0, W, H)


def test_calibration_comments_and_commas(tmp_path: Path) -> None:
    """Comments are skipped, commas accepted; distortion coefficients after fx fy cx cy are returned."""
    p = tmp_path / "calibration.txt"
    p.write_text("# fx fy cx cy k1 k2 p1 p2\n\n517.3, 516.5, 318.6, 255.3, 0.26, -0.95, 0.0, 0.0\n")
    assert read_calibration(p) == ((517.3, 516.5, 318.6, 255.3), (0.26, -0.95, 0.0, 0.0))


@pytest.mark.parametrize(
    ("cfg", "expected"),
    [
        (DatasetConfig(start=1, stride=2), [1, 3]),
        (DatasetConfig(start=1, stride=2, max_frames=1), [1]),
        (DatasetConfig(max_frames=3), [0, 1, 2]),
        (DatasetConfig(start=4), [4]),
        (DatasetConfig(stride=3), [0, 3]),
    ],
)
def test_start_stride_max_frames(seq_dir: Path, cfg: DatasetConfig, expected: list[int]) -> None:
    """Frame selection picks the expected associated frames; frame.index restarts at 0."""
    seq = TumSequence(seq_dir, cfg)
    assert len(seq) == len(expected)
    np.testing.assert_allclose(seq.timestamps_s, T0 + 0.1 * np.array(expected), atol=1e-6)
    fr = seq.frame(len(expected) - 1)
    assert fr.index == len(expected) - 1
    np.testing.assert_array_equal(fr.rgb, _rgb_image(expected[-1]))


def test_start_past_end(seq_dir: Path) -> None:
    """start beyond the sequence leaves no frames: DatasetError."""
    with pytest.raises(DatasetError, match="no frames left"):
        TumSequence(seq_dir, DatasetConfig(start=N_FRAMES))


@pytest.mark.parametrize(
    "kwargs", [{"start": -1}, {"stride": 0}, {"max_frames": -2}, {"depth_scale": 0.0}, {"intrinsics": [1.0, 2.0, 3.0]}]
)
def test_dataset_config_validation(kwargs: dict) -> None:
    """Invalid DatasetConfig values raise ValueError."""
    with pytest.raises(ValueError):
        DatasetConfig(**kwargs)


def test_frame_index_out_of_range(seq_dir: Path) -> None:
    """frame(i) outside [0, len) raises IndexError."""
    seq = TumSequence(seq_dir)
    with pytest.raises(IndexError):
        seq.frame(N_FRAMES)
    with pytest.raises(IndexError):
        seq.frame(-1)


def test_lazy_loading(seq_dir: Path) -> None:
    """A file deleted after construction only fails when its frame is read, naming the file."""
    seq = TumSequence(seq_dir)
    missing = seq_dir / f"rgb/{T0 + 0.2:.6f}.png"
    missing.unlink()
    missing_depth = seq_dir / f"depth/{T0 + 0.3 + 0.005:.6f}.png"
    missing_depth.unlink()
    assert seq.frame(0).index == 0
    assert seq.frame(1).index == 1
    with pytest.raises(DatasetError, match=str(missing.name)):
        seq.frame(2)
    with pytest.raises(DatasetError, match=str(missing_depth.name)):
        seq.frame(3)
    assert seq.frame(4).index == 4


def test_constructor_reads_no_images(seq_dir: Path) -> None:
    """Construction touches only the list files: all images may be missing until a frame is read."""
    for p in (seq_dir / "rgb").iterdir():
        p.unlink()
    seq = TumSequence(seq_dir)
    assert len(seq) == N_FRAMES
    with pytest.raises(DatasetError, match="image file not found"):
        seq.frame(0)


# --------------------------------------------------------------------------------------------------
# Bad input


def test_missing_folder(tmp_path: Path) -> None:
    """A missing sequence folder raises DatasetError naming it."""
    with pytest.raises(DatasetError, match="nope"):
        TumSequence(tmp_path / "nope")


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt"])
def test_missing_list_file(seq_dir: Path, name: str) -> None:
    """A missing rgb.txt / depth.txt raises DatasetError naming the file."""
    (seq_dir / name).unlink()
    with pytest.raises(DatasetError, match=name):
        TumSequence(seq_dir)


def test_malformed_list_line_has_line_number(seq_dir: Path) -> None:
    """A line without a filename is reported with its line number (comments count)."""
    lines = (seq_dir / "rgb.txt").read_text().splitlines()
    lines.insert(3, "1305031102.5")  # becomes line 4
    (seq_dir / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:4: expected 'timestamp filename'"):
        TumSequence(seq_dir)


def test_bad_timestamp_has_line_number(seq_dir: Path) -> None:
    """A non-numeric timestamp is reported with its line number."""
    lines = (seq_dir / "depth.txt").read_text().splitlines()
    lines[2] = "abc depth/x.png"
    (seq_dir / "depth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"depth\.txt:3: bad timestamp 'abc'"):
        TumSequence(seq_dir)


def test_empty_list_file(seq_dir: Path) -> None:
    """A list with only comments has no entries."""
    (seq_dir / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(DatasetError, match="no entries"):
        TumSequence(seq_dir)


def test_read_list_file(seq_dir: Path) -> None:
    """read_list_file returns stamps and names, skipping comments and blank lines."""
    stamps, names = read_list_file(seq_dir / "depth.txt")
    assert stamps.shape == (N_FRAMES,)
    assert names[0] == f"depth/{T0 + 0.005:.6f}.png"


def test_missing_image_file(seq_dir: Path) -> None:
    """An rgb.txt entry pointing to no file fails on read, naming the file."""
    with (seq_dir / "rgb.txt").open("a") as f:
        f.write(f"{T0 + 1.0:.6f} rgb/ghost.png\n")
    with (seq_dir / "depth.txt").open("a") as f:
        f.write(f"{T0 + 1.0:.6f} depth/{T0 + 0.005:.6f}.png\n")  # an existing depth file
    seq = TumSequence(seq_dir)
    assert len(seq) == N_FRAMES + 1
    with pytest.raises(DatasetError, match="ghost.png"):
        seq.frame(N_FRAMES)


def test_corrupt_image(seq_dir: Path) -> None:
    """Random bytes in a PNG file raise DatasetError naming the file."""
    bad = seq_dir / f"rgb/{T0 + 0.1:.6f}.png"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, size=300, dtype=np.uint8).tobytes())
    seq = TumSequence(seq_dir)
    with pytest.raises(DatasetError, match=rf"{bad.name}.*cannot read"):
        seq.frame(1)


def test_corrupt_depth(seq_dir: Path) -> None:
    """Random bytes in a depth PNG raise DatasetError naming the file."""
    bad = seq_dir / f"depth/{T0 + 0.005:.6f}.png"
    bad.write_bytes(b"\x89PNG garbage" * 10)
    with pytest.raises(DatasetError, match=bad.name):
        TumSequence(seq_dir).frame(0)


def test_8bit_depth(seq_dir: Path) -> None:
    """An 8-bit depth PNG raises DatasetError saying 16-bit is needed."""
    bad = seq_dir / f"depth/{T0 + 0.1 + 0.005:.6f}.png"
    assert cv2.imwrite(str(bad), np.full((H, W), 7, dtype=np.uint8))
    seq = TumSequence(seq_dir)
    with pytest.raises(DatasetError, match=rf"{bad.name}.*16-bit"):
        seq.frame(1)


def test_colour_depth_png(seq_dir: Path) -> None:
    """A 3-channel depth image raises DatasetError."""
    bad = seq_dir / f"depth/{T0 + 0.005:.6f}.png"
    assert cv2.imwrite(str(bad), np.zeros((H, W, 3), dtype=np.uint16))
    with pytest.raises(DatasetError, match="single-channel"):
        TumSequence(seq_dir).frame(0)


def test_rgb_depth_size_mismatch(seq_dir: Path) -> None:
    """A depth image of another size than its colour image raises DatasetError naming the depth file."""
    bad = seq_dir / f"depth/{T0 + 0.2 + 0.005:.6f}.png"
    assert cv2.imwrite(str(bad), np.ones((H + 2, W), dtype=np.uint16))
    seq = TumSequence(seq_dir)
    with pytest.raises(DatasetError, match=rf"{bad.name}.*{W}x{H + 2}"):
        seq.frame(2)


def test_rgb_size_change_in_sequence(seq_dir: Path) -> None:
    """A colour frame of another size than the first raises DatasetError naming it."""
    bad = seq_dir / f"rgb/{T0 + 0.4:.6f}.png"
    assert cv2.imwrite(str(bad), np.zeros((H, W + 4, 3), dtype=np.uint8))
    seq = TumSequence(seq_dir)
    with pytest.raises(DatasetError, match=bad.name):
        seq.frame(4)


def test_no_timestamp_matches(seq_dir: Path) -> None:
    """Depth stamps shifted by 1 s: nothing associates within 0.02 s."""
    lines = [ln for ln in (seq_dir / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    shifted = [f"{float(ln.split()[0]) + 1.0:.6f} {ln.split()[1]}" for ln in lines]
    (seq_dir / "depth.txt").write_text("\n".join(shifted) + "\n")
    with pytest.raises(DatasetError, match="no rgb.txt/depth.txt timestamps match"):
        TumSequence(seq_dir)
    # A larger window accepts them again.
    assert len(TumSequence(seq_dir, DatasetConfig(max_time_diff_s=1.01))) >= 1


def test_missing_calibration(tmp_path: Path) -> None:
    """No calibration.txt and no override: CalibrationError naming the file, raised on first use."""
    root = _make_sequence(tmp_path / "s", calibration=None)
    seq = TumSequence(root)  # construction does not need intrinsics
    with pytest.raises(CalibrationError, match="calibration.txt"):
        _ = seq.intrinsics
    with pytest.raises(CalibrationError, match="calibration.txt"):
        seq.frame(0)


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("# c\n4.0 4.5 3.5\n", r"calibration\.txt:2: .*3 values"),
        ("-4.0 4.5 3.5 2.5\n", r"calibration\.txt.*focal lengths must be > 0"),
        ("4.0 0 3.5 2.5\n", r"calibration\.txt.*focal lengths must be > 0"),
        ("4.0 4.5 8.0 2.5\n", r"calibration\.txt.*principal point \(8\.0, 2\.5\) lies outside the 8x6 image"),
        ("4.0 4.5 3.5 -0.1\n", r"calibration\.txt.*principal point"),
        ("4.0 4.5 3.5 6.0\n", r"calibration\.txt.*principal point"),
        ("fx fy cx cy\n", r"calibration\.txt:1: expected numbers"),
        ("nan 4.5 3.5 2.5\n", r"calibration\.txt.*finite"),
        ("# only a comment\n", r"calibration\.txt: no 'fx fy cx cy' line"),
    ],
)
def test_bad_calibration(tmp_path: Path, text: str, pattern: str) -> None:
    """Each bad calibration file raises CalibrationError with a message naming the file."""
    seq = TumSequence(_make_sequence(tmp_path / "s", calibration=text))
    with pytest.raises(CalibrationError, match=pattern):
        _ = seq.intrinsics


def test_bad_override_intrinsics(seq_dir: Path) -> None:
    """An invalid dataset.intrinsics override raises CalibrationError naming its source."""
    seq = TumSequence(seq_dir, DatasetConfig(intrinsics=[4.0, 4.0, 100.0, 2.0]))
    with pytest.raises(CalibrationError, match="dataset.intrinsics"):
        _ = seq.intrinsics


def test_errors_are_cemslam_errors() -> None:
    """The dataset errors derive from CemslamError (the CLI's one-line error path)."""
    assert issubclass(DatasetError, CemslamError) and issubclass(CalibrationError, CemslamError)


# --------------------------------------------------------------------------------------------------
# Intrinsics.scaled


def test_intrinsics_scaled_half() -> None:
    """640x480 at 0.5: focal lengths halve, cx = (cx + 0.5) * 0.5 - 0.5, size 320x240."""
    K = Intrinsics(585.0, 580.0, 320.0, 240.0, 640, 480)
    S = K.scaled(0.5)
    assert (S.width, S.height) == (320, 240)
    assert S.fx == pytest.approx(292.5) and S.fy == pytest.approx(290.0)
    assert S.cx == pytest.approx((320.0 + 0.5) * 0.5 - 0.5) == pytest.approx(159.75)
    assert S.cy == pytest.approx(119.75)
    assert K.scaled(1.0) == K


def test_intrinsics_scaled_uses_rounded_size() -> None:
    """A factor that does not divide the size: the scale is the realised ratio new/old per axis."""
    K = Intrinsics(10.0, 10.0, 4.5, 2.5, 10, 6)
    S = K.scaled(0.33)  # 3.3 -> 3, 1.98 -> 2
    assert (S.width, S.height) == (3, 2)
    assert S.fx == pytest.approx(3.0) and S.fy == pytest.approx(10.0 / 3.0)
    assert S.cx == pytest.approx(5.0 * 0.3 - 0.5)


# --------------------------------------------------------------------------------------------------
# Real sequence


@pytest.mark.needs_data("7scenes_seq_a")
def test_real_7scenes_sequence(shared_data: Path) -> None:
    """600 frames, 585/585/320/240, 640x480, depth below 10 m, ground truth present."""
    seq = TumSequence(shared_data / "7scenes_seq_a")
    assert len(seq) == 600
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (585.0, 585.0, 320.0, 240.0, 640, 480)
    fr = seq.frame(0)
    assert fr.rgb.shape == (480, 640, 3) and fr.rgb.dtype == np.uint8
    assert fr.depth_m.shape == (480, 640) and fr.depth_m.dtype == np.float32
    assert 0.0 < float(fr.depth_m.max()) < 10.0
    assert 0.5 < float((fr.depth_m > 0).mean()) <= 1.0
    assert seq.groundtruth_path == shared_data / "7scenes_seq_a" / "groundtruth.txt"
    assert seq.timestamps_s[1] - seq.timestamps_s[0] == pytest.approx(1.0 / 30.0, abs=1e-5)


# Repeated (re-sent) images


def _repeat_file(root: Path, list_name: str, frame: int) -> None:
    """Make ``frame``'s entry in ``list_name`` point at a byte-for-byte copy of the previous frame's file."""
    lines = (root / list_name).read_text().splitlines()
    entries = [k for k, ln in enumerate(lines) if ln and not ln.startswith("#")]
    prev_name = lines[entries[frame - 1]].split()[1]
    name = lines[entries[frame]].split()[1]
    (root / name).write_bytes((root / prev_name).read_bytes())


def test_repeated_images_are_passed_over_with_the_time_of_their_depth(tmp_path: Path) -> None:
    """Colour repeated at 1, depth at 3, both at 4 (of 0-5): frames 0, 2, 5 are yielded; a re-sent depth keeps
    the capture time of the frame that first had it."""
    root = _make_sequence(tmp_path / "seq", n=6)
    _repeat_file(root, "rgb.txt", 1)
    _repeat_file(root, "depth.txt", 3)
    _repeat_file(root, "rgb.txt", 4)
    _repeat_file(root, "depth.txt", 4)
    seq = TumSequence(root)
    assert [f.index for f in seq.frames()] == [0, 2, 5]
    t = seq.timestamps_s
    assert [(r["frame"], r["repeats"]) for r in seq.repeated] == [(1, "colour"), (3, "depth"), (4, "colour+depth")]
    # frame 1's depth is its own; frames 3 and 4 carry frame 2's depth
    assert [r["pose_at_s"] for r in seq.repeated] == [t[1], t[2], t[2]]
    assert [r["timestamp_s"] for r in seq.repeated] == [t[1], t[3], t[4]]
    assert seq.skipped == []


def test_repeated_images_tracked_when_asked(tmp_path: Path) -> None:
    root = _make_sequence(tmp_path / "seq", n=4)
    _repeat_file(root, "rgb.txt", 2)
    seq = TumSequence(root, DatasetConfig(repeated_images="track"))
    assert [f.index for f in seq.frames()] == [0, 1, 2, 3]
    assert seq.repeated == []


def test_repeated_colour_only_in_rgb_only_mode(tmp_path: Path) -> None:
    """Without depth, a re-sent colour image keeps the previous frame's capture time."""
    root = _make_sequence(tmp_path / "seq", n=4)
    _repeat_file(root, "rgb.txt", 2)
    seq = TumSequence(root, DatasetConfig(rgb_only=True))
    assert [f.index for f in seq.frames()] == [0, 1, 3]
    assert seq.repeated == [{"frame": 2, "timestamp_s": seq.timestamps_s[2], "repeats": "colour",
                             "pose_at_s": seq.timestamps_s[1]}]


def test_repeat_of_an_unreadable_frame_is_not_a_repeat(tmp_path: Path) -> None:
    """After a bad frame there is nothing to compare with: the next frame is read as usual."""
    root = _make_sequence(tmp_path / "seq", n=4)
    lines = (root / "rgb.txt").read_text().splitlines()
    (root / lines[2 + 1].split()[1]).write_bytes(b"not an image")  # frame 1 (after two comment lines)
    _repeat_file(root, "rgb.txt", 2)
    seq = TumSequence(root)
    got = [f.index for f in seq.frames()]
    assert [s["frame"] for s in seq.skipped] == [1, 2]  # frame 2 now holds frame 1's (broken) bytes
    assert got == [0, 3] and seq.repeated == []


def test_repeated_images_config_validated() -> None:
    with pytest.raises(ValueError, match="repeated_images"):
        DatasetConfig(repeated_images="drop")


@pytest.mark.needs_data("7scenes_seq_a")
def test_7scenes_repeats_found(shared_data: Path) -> None:
    """The 7-Scenes excerpt re-sends colour and depth images, often on different frames (checked byte-wise)."""
    seq = TumSequence(shared_data / "7scenes_seq_a", DatasetConfig(max_frames=260))
    n = sum(1 for _ in seq.frames())
    kinds = {r["repeats"] for r in seq.repeated}
    assert n + len(seq.repeated) == 260
    assert "colour" in kinds and "depth" in kinds


def test_uniform_images_are_not_repeats(tmp_path: Path) -> None:
    """Two black frames with no depth in a row (a blackout) are alike without being re-sent: both are read."""
    root = _make_sequence(tmp_path / "seq", n=4)
    for list_name, image in (("rgb.txt", np.zeros((H, W, 3), np.uint8)), ("depth.txt", np.zeros((H, W), np.uint16))):
        names = [ln.split()[1] for ln in (root / list_name).read_text().splitlines() if ln and not ln.startswith("#")]
        for k in (1, 2):
            assert cv2.imwrite(str(root / names[k]), image)
    seq = TumSequence(root)
    assert [f.index for f in seq.frames()] == [0, 1, 2, 3] and seq.repeated == []


def test_non_ascii_file_names(tmp_path: Path) -> None:
    """File names are kept compactly as bytes: non-ASCII names and spaces come back as written."""
    root = _make_sequence(tmp_path / "seq", n=2)
    lines = (root / "rgb.txt").read_text().splitlines()
    t, name = lines[3].split()
    (root / name).rename(root / "rgb" / "bild_ü.png")
    lines[3] = f"{t} rgb/bild_ü.png"
    (root / "rgb.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    seq = TumSequence(root)
    assert seq.frame(1).rgb_path == root / "rgb" / "bild_ü.png"
    np.testing.assert_array_equal(seq.frame(1).rgb, _rgb_image(1))


# --------------------------------------------------------------------------------------------------
# Colour decoded at the working size

def _smooth_rgb(i: int, h: int, w: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB of smooth gradients and a square (what JPEG keeps well), different per ``i``."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([u / w * 200 + 20 * i, v / h * 180 + 30, (u + v) / (h + w) * 150 + 50], axis=2)
    img[h // 4: h // 2, w // 4: w // 2] = (230, 40, 90)
    return np.clip(img, 0, 255).astype(np.uint8)


def _sized_sequence(root: Path, h: int, w: int, ext: str, n: int = 3, calibration: str = "50 50 31.5 23.5\n") -> Path:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = [], []
    for i in range(n):
        t = T0 + 0.1 * i
        assert cv2.imwrite(str(root / f"rgb/{t:.6f}.{ext}"), _smooth_rgb(i, h, w)[..., ::-1].copy(),
                           [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == "jpg" else [])
        assert cv2.imwrite(str(root / f"depth/{t:.6f}.png"), np.full((h, w), 5000 + 100 * i, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.{ext}")
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "calibration.txt").write_text(calibration)
    return root


@pytest.mark.parametrize("factor", [2, 4, 8])
def test_jpeg_colour_is_decoded_at_the_working_size(tmp_path: Path, factor: int) -> None:
    from cemslam.geometry.resolution import shrink

    seq = TumSequence(_sized_sequence(tmp_path / "jpg", 48, 64, "jpg"))
    frames = list(seq.frames(colour_factor=factor))
    assert len(frames) == 3
    for fr in frames:
        full = seq.frame(fr.index)
        assert fr.rgb_factor == factor and full.rgb_factor == 1
        assert fr.rgb.shape == (48 // factor, 64 // factor, 3) and fr.rgb.dtype == np.uint8
        assert fr.depth_m.shape == (48, 64)  # depth and intrinsics stay at full resolution
        np.testing.assert_array_equal(fr.depth_m, full.depth_m)
        assert fr.intrinsics == full.intrinsics
        np.testing.assert_array_equal(seq.frame(fr.index, factor).rgb, fr.rgb)
        # The decoder's own scaling: the area-averaged full decode, to a few grey levels.
        ref = shrink(full.rgb, factor, fr.rgb.shape).astype(int)
        assert np.abs(fr.rgb.astype(int) - ref).mean() < 3.0
        assert np.abs(fr.rgb.astype(int) - ref).mean() < np.abs(np.roll(fr.rgb, 2, axis=1).astype(int) - ref).mean()


def test_colour_is_decoded_in_full_where_the_format_or_size_does_not_allow_a_smaller_decode(tmp_path: Path) -> None:
    png = TumSequence(_sized_sequence(tmp_path / "png", 48, 64, "png"))  # PNG: no decoder scaling
    for fr, full in zip(png.frames(colour_factor=2), png.frames(), strict=True):
        assert fr.rgb_factor == 1
        np.testing.assert_array_equal(fr.rgb, full.rgb)
    jpg = TumSequence(_sized_sequence(tmp_path / "jpg", 48, 64, "jpg"))
    assert {f.rgb_factor for f in jpg.frames(colour_factor=3)} == {1}  # only 2, 4 and 8
    assert {f.rgb_factor for f in jpg.frames(colour_factor=1)} == {1}
    odd = TumSequence(_sized_sequence(tmp_path / "odd", 46, 64, "jpg"))  # 46 rows: not a multiple of 4
    assert {f.rgb_factor for f in odd.frames(colour_factor=4)} == {1}
    assert {f.rgb_factor for f in odd.frames(colour_factor=2)} == {2}
    # Undistortion maps full-resolution pixels.
    distorted = TumSequence(_sized_sequence(tmp_path / "dist", 48, 64, "jpg", calibration="50 50 31.5 23.5 0.05 0 0 0\n"))
    frames = list(distorted.frames(colour_factor=2))
    assert {f.rgb_factor for f in frames} == {1} and frames[0].rgb.shape == (48, 64, 3)


def test_a_jpeg_of_another_size_is_named_when_decoded_smaller(tmp_path: Path) -> None:
    root = _sized_sequence(tmp_path / "jpg", 48, 64, "jpg")
    bad = sorted((root / "rgb").iterdir())[1]
    assert cv2.imwrite(str(bad), np.zeros((48, 80, 3), np.uint8))
    seq = TumSequence(root)
    with pytest.raises(DatasetError, match=rf"{bad.name}: image is 80x48, the sequence is 64x48"):
        seq.frame(1, 2)
