"""Tests of `cemslam.synth.writer`: the whip pan and the all-or-nothing folder write."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cemslam.errors import SynthError
from cemslam.synth import SynthConfig, generate_sequence
from cemslam.synth.render import Renderer
from cemslam.synth.writer import apply_whip_pan

TINY = {"width": 32, "height": 24, "n_frames": 4, "seed": 1}


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_whip_pan_profile() -> None:
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (8, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(8, 3))
    assert apply_whip_pan(poses, SynthConfig(n_frames=8)) is poses
    out = apply_whip_pan(poses, SynthConfig(n_frames=8, whip_pan=(2, 5), whip_pan_deg=60.0))
    np.testing.assert_array_equal(out[:, :3, 3], poses[:, :3, 3])  # positions untouched
    for i in (0, 1, 5, 6, 7):
        np.testing.assert_array_equal(out[i], poses[i])
    # sin^2 profile over the 3 pan frames: 60 * sin^2(pi k / 4), k = 1, 2, 3.
    assert [round(_angle_deg(poses[i, :3, :3].T @ out[i, :3, :3]), 9) for i in (2, 3, 4)] == [30.0, 60.0, 30.0]
    R = out[3, :3, :3]  # about the camera's y axis: y stays, x turns by 60 deg towards -z
    np.testing.assert_allclose(R[:, 1], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [0.5, 0.0, -np.sqrt(3) / 2], atol=1e-12)


def test_failed_render_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = Renderer.render

    def failing(self: Renderer, T: np.ndarray, t_s: float, rng: np.random.Generator) -> object:
        if t_s > 0.05:
            raise RuntimeError("render failed")
        return real(self, T, t_s, rng)

    monkeypatch.setattr(Renderer, "render", failing)
    with pytest.raises(RuntimeError, match="render failed"):
        generate_sequence(tmp_path / "seq", SynthConfig(**TINY))  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_the_whole_folder(tmp_path: Path) -> None:
    out = tmp_path / "seq"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    with pytest.raises(SynthError, match="not empty"):
        generate_sequence(out, SynthConfig(**TINY))  # type: ignore[arg-type]
    assert generate_sequence(out, SynthConfig(**TINY), overwrite=True) == out  # type: ignore[arg-type]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # no temporary or old folder left
    names = sorted(p.name for p in out.iterdir())
    assert names == ["README.txt", "calibration.txt", "depth", "depth.txt", "groundtruth.txt", "rgb", "rgb.txt"]
    assert len(list((out / "rgb").iterdir())) == 4 and (out / "calibration.txt").read_text() == "29.25 29.25 16.0 12.0\n"


def test_readme_records_the_config(tmp_path: Path) -> None:
    out = generate_sequence(tmp_path / "seq", SynthConfig(**TINY, blackout=(1, 2), moving_objects=1))  # type: ignore[arg-type]
    text = (out / "README.txt").read_text()
    assert text.startswith("SYNTHETIC RGB-D sequence")
    assert "Frames 1 to 1 are all black with zero depth" in text and "1 boxes move independently" in text
    assert '"blackout": [\n    1,\n    2\n  ]' in text and '"seed": 1' in text
    assert "with\n7 objects inside" in text  # 1 moving + 6 static; the room's 6 faces do not count


def test_rejects_a_non_config(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="SynthConfig"):
        generate_sequence(tmp_path / "seq", {"width": 32})  # type: ignore[arg-type]


def test_motion_blur_changes_colour_only(tmp_path: Path) -> None:
    """``exposure`` blurs the colour images (less high-frequency energy than the sharp ones) and leaves depth and
    ground truth as they are; 0 renders exactly the sharp images."""
    import cv2

    base = {"width": 128, "height": 96, "n_frames": 3, "seed": 3, "rgb_format": "png", "mean_rot_speed_dps": 90.0,
            "motion_freq_hz": (0.3, 1.0)}
    sharp = generate_sequence(tmp_path / "sharp", SynthConfig(**base))
    blurred = generate_sequence(tmp_path / "blur", SynthConfig(**base, exposure=1.0))
    for name in ("groundtruth.txt", "rgb.txt", "depth.txt"):
        assert (sharp / name).read_text() == (blurred / name).read_text()
    for d0, d1 in zip(sorted((sharp / "depth").iterdir()), sorted((blurred / "depth").iterdir()), strict=True):
        np.testing.assert_array_equal(cv2.imread(str(d0), cv2.IMREAD_UNCHANGED), cv2.imread(str(d1), cv2.IMREAD_UNCHANGED))
    energy = []
    for folder in (sharp, blurred):
        img = cv2.imread(str(sorted((folder / "rgb").iterdir())[1]), cv2.IMREAD_GRAYSCALE).astype(np.float64)
        energy.append(float(np.mean(np.abs(cv2.Laplacian(img, cv2.CV_64F)))))
    assert energy[1] < 0.9 * energy[0], energy  # (measured: 0.79x)
