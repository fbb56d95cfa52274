"""Colour/depth registration: the offset of synthetic frames with a known shift (`cemslam.io.registration`), and
the input check on the sample, its misregistered or desynchronised twins and the real sequences."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.io.input_checks import (
    MAX_REGISTRATION_OFFSET_PX,
    check_registration,
    judge_registration,
    registration_frames,
    run_input_checks,
)
from cemslam.io.registration import MIN_EDGE_PIXELS, RegistrationOffset, depth_contours, frame_offset, match_offset
from cemslam.io.tum import DatasetConfig, TumSequence

CopySample = Callable[[Path, int], Path]  # the conftest fixture `copy_sample`


def _boxes(shift: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, np.ndarray]:
    """A 240x320 frame: three bright boxes on a dark, noisy wall (gray (240, 320) uint8) and their depth
    ((240, 320) float32 metres: boxes at 1-1.5 m before a wall at 3 m), the depth moved by ``shift`` = (x, y) px."""
    rng = np.random.default_rng(0)
    gray = rng.integers(40, 60, (240, 320)).astype(np.uint8)
    depth = np.full((240, 320), 3.0, np.float32)
    for (x0, y0, x1, y1), z in zip([(40, 50, 110, 140), (150, 30, 210, 90), (200, 130, 290, 210)], (1.0, 1.2, 1.5),
                                   strict=True):
        gray[y0:y1, x0:x1] = 200
        depth[y0 + shift[1]:y1 + shift[1], x0 + shift[0]:x1 + shift[0]] = z
    return gray, depth


def test_contours_are_the_near_side_of_a_depth_jump() -> None:
    depth = np.full((5, 6), 2.0, np.float32)
    depth[:, 3:] = 1.0  # a near surface on the right
    depth[0, 0] = 0.0  # no reading: not an edge
    c = depth_contours(depth)
    assert c[:, 3].all() and c.sum() == 5  # the near column next to the jump only


@pytest.mark.parametrize("shift", [(0, 0), (9, 0), (0, -7), (-14, 5)])
def test_the_offset_is_the_shift_back_onto_the_colour_edges(shift: tuple[int, int]) -> None:
    gray, depth = _boxes(shift)
    o = match_offset(gray, depth, 160.0, 120.0)
    assert o is not None and (o.dx, o.dy) == (-shift[0], -shift[1]) and o.zoom == pytest.approx(1.0, abs=0.02)
    assert o.shift_px == pytest.approx(np.hypot(*shift))


def test_a_scale_difference_of_the_two_cameras_is_no_offset() -> None:
    gray, depth = _boxes()
    zoomed = cv2.resize(depth, None, fx=1.12, fy=1.12, interpolation=cv2.INTER_NEAREST)  # about the centre
    y0, x0 = (zoomed.shape[0] - 240) // 2, (zoomed.shape[1] - 320) // 2
    o = match_offset(gray, zoomed[y0:y0 + 240, x0:x0 + 320], 159.5, 119.5)
    assert o is not None and o.shift_px <= 1.5 and o.zoom == pytest.approx(1 / 1.12, abs=0.03)


def test_flat_depth_gives_no_offset_and_shapes_are_checked() -> None:
    gray, _ = _boxes()
    assert match_offset(gray, np.full((240, 320), 2.0, np.float32), 160.0, 120.0) is None
    assert MIN_EDGE_PIXELS > 0
    with pytest.raises(ValueError, match="same size"):
        match_offset(gray, np.zeros((120, 160), np.float32), 80.0, 60.0)


def test_full_resolution_frames_are_measured_at_working_resolution() -> None:
    gray, depth = _boxes((8, 0))
    rgb = cv2.cvtColor(cv2.resize(gray, (640, 480), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2RGB)
    big = cv2.resize(depth, (640, 480), interpolation=cv2.INTER_NEAREST)
    o = frame_offset(rgb, big, np.array([585.0, 585.0, 319.5, 239.5]))
    assert o is not None and (o.dx, o.dy) == (-8, 0)  # 16 px at 640 wide


def test_the_check_warns_when_two_thirds_of_the_frames_are_off() -> None:
    def offsets(n_off: int, n: int = 15) -> list[RegistrationOffset | None]:
        return [RegistrationOffset(7 if k < n_off else 6, 0, 1.0, 500) for k in range(n)] + [None]

    silent, warns = judge_registration(offsets(9)), judge_registration(offsets(10))
    assert silent.ok and silent.details["frames_off"] == 9 and silent.details["frames_read"] == 16
    assert not warns.ok and "in 10 of 15 frames" in warns.message and warns.details["median_offset_px"] == 7.0
    few = judge_registration(offsets(2, 2))
    assert few.ok and "too few depth contours" in few.message
    assert registration_frames(60) == [0, 4, 8, 13, 17, 21, 25, 30, 34, 38, 42, 46, 51, 55, 59]
    assert registration_frames(5) == [0, 1, 2, 3, 4]


def _failed(root: Path, caplog: pytest.LogCaptureFixture) -> dict:
    seq = TumSequence(root)
    with caplog.at_level(logging.WARNING, logger="cemslam.io.input_checks"):
        results = run_input_checks(seq, None, 0.02)
    failed = [r for r in results if not r.ok]
    assert [r.check for r in failed] == ["colour_depth_registration"]
    warnings = [r.getMessage() for r in caplog.records if r.name == "cemslam.io.input_checks"]
    assert len(warnings) == 1 and "\n" not in warnings[0] and failed[0].message in warnings[0]
    assert "register the depth to the colour camera" in warnings[0]
    return failed[0].details


def test_the_sample_lines_up(sample_dir: Path) -> None:
    r = check_registration(TumSequence(sample_dir))
    assert r.ok and r.details["frames_used"] == 15 and r.details["frames_off"] <= 2


@pytest.mark.parametrize("shift", [8, 16])
def test_depth_shifted_against_the_colour_is_warned(tmp_path: Path, copy_sample: CopySample,
                                                   caplog: pytest.LogCaptureFixture, shift: int) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    for p in (root / "depth").iterdir():
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        moved = np.zeros_like(d)
        moved[:, shift:] = d[:, :-shift]
        assert cv2.imwrite(str(p), moved)
    details = _failed(root, caplog)
    assert details["frames_used"] == 5 and details["median_offset_px"] == pytest.approx(shift, abs=1.5)
    assert details["median_offset_px"] > MAX_REGISTRATION_OFFSET_PX


def test_depth_of_other_frames_is_warned(tmp_path: Path, copy_sample: CopySample,
                                         caplog: pytest.LogCaptureFixture) -> None:
    """Colour frame k with the depth image of frame k + 5 (k - 5 for the last five): the camera moved."""
    root = copy_sample(tmp_path / "seq", 10)
    lines = (root / "depth.txt").read_text().splitlines()
    names = [ln.split()[1] for ln in lines]
    (root / "depth.txt").write_text("".join(f"{ln.split()[0]} {names[k + 5 if k < 5 else k - 5]}\n"
                                            for k, ln in enumerate(lines)))
    assert _failed(root, caplog)["median_offset_px"] > 10


def test_mirrored_depth_is_warned(tmp_path: Path, copy_sample: CopySample, caplog: pytest.LogCaptureFixture) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    for p in (root / "depth").iterdir():
        assert cv2.imwrite(str(p), cv2.imread(str(p), cv2.IMREAD_UNCHANGED)[:, ::-1])
    _failed(root, caplog)


def test_too_few_contours_or_colour_only_is_not_judged(tmp_path: Path, copy_sample: CopySample) -> None:
    root = copy_sample(tmp_path / "seq", 5)
    for p in (root / "depth").iterdir():
        assert cv2.imwrite(str(p), np.full((240, 320), 10000, np.uint16))  # a flat 2 m: no contours
    r = check_registration(TumSequence(root))
    assert r.ok and r.details["frames_read"] == 5 and r.details["frames_used"] == 0 and "too few" in r.message
    assert check_registration(TumSequence(root, DatasetConfig(rgb_only=True))).message == "colour only: depth not read"


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.needs_data(n))
                                  for n in ("7scenes_seq_a", "tum_fr1_rpy_dev", "bonn_crowd_dev")])
def test_real_sequences_line_up(shared_data: Path, name: str) -> None:
    """Silent on real data, 7-Scenes' unregistered colour and depth cameras (~10 % scale apart) included."""
    r = check_registration(TumSequence(shared_data / name))
    assert r.ok and r.details["frames_used"] == 15 and r.details["frames_off"] <= 5, r.message
