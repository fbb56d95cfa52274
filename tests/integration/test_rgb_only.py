"""RGB-only mode: reading a TUM folder without any depth, and ``cemslam run --rgb-only`` end to end."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from cemslam.cli import main
from cemslam.config import load_config
from cemslam.errors import DatasetError
from cemslam.frontend.depth_net import DepthNet, DepthNetConfig
from cemslam.frontend.depth_predictor import BUNDLED_DEPTH_CHECKPOINT
from cemslam.io.tum import DatasetConfig, TumSequence
from cemslam.slam.pipeline import run_sequence


def _rgb_only_copy(sample_dir: Path, dst: Path, n: int) -> Path:
    """The first ``n`` colour frames of the sample as a TUM folder with no depth.txt and no depth/ at all."""
    (dst / "rgb").mkdir(parents=True)
    lines = [ln for ln in (sample_dir / "rgb.txt").read_text().splitlines() if ln and not ln.startswith("#")][:n]
    (dst / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(lines) + "\n")
    for ln in lines:
        shutil.copy(sample_dir / ln.split()[1], dst / ln.split()[1])
    for name in ("groundtruth.txt", "calibration.txt"):
        shutil.copy(sample_dir / name, dst / name)
    return dst


def _constant_depth_checkpoint(path: Path, depth_m: float) -> Path:
    """A depth checkpoint whose network predicts ``depth_m`` everywhere (untrained: zero head)."""
    cfg = DepthNetConfig(base_channels=4, max_channels=8, levels=3, init_depth_m=depth_m)
    net = DepthNet(cfg)
    torch.save({"model": net.state_dict(), "step": 0,
                "config": {"model": "depthnet", "width": 64, "height": 48, "net": dataclasses.asdict(cfg)}}, path)
    return path


def test_loader_without_depth(sample_dir: Path, tmp_path: Path) -> None:
    seq_dir = _rgb_only_copy(sample_dir, tmp_path / "seq", 8)
    assert not (seq_dir / "depth.txt").exists() and not (seq_dir / "depth").exists()
    seq = TumSequence(seq_dir, DatasetConfig(rgb_only=True, start=2, max_frames=5))
    assert len(seq) == 5
    stamps = [float(ln.split()[0]) for ln in (seq_dir / "rgb.txt").read_text().splitlines()[1:]]
    np.testing.assert_allclose(seq.timestamps_s, stamps[2:7])
    frames = list(seq)
    assert [f.index for f in frames] == list(range(5))
    for f in frames:
        assert f.depth_m is None and f.rgb.shape == (f.intrinsics.height, f.intrinsics.width, 3)
    # Without the flag, a missing depth.txt stays an error.
    with pytest.raises(DatasetError, match="depth.txt"):
        TumSequence(seq_dir)


def test_rgb_only_ignores_existing_depth(sample_dir: Path) -> None:
    seq = TumSequence(sample_dir, DatasetConfig(rgb_only=True, max_frames=3))
    assert all(f.depth_m is None for f in seq)
    assert TumSequence(sample_dir, DatasetConfig(max_frames=3)).frame(0).depth_m is not None


def test_predicted_depth_replaces_sensor_depth_everywhere(sample_dir: Path, tmp_path: Path) -> None:
    """With a network that predicts a constant depth, tracking and the map both use that depth."""
    import open3d as o3d

    seq_dir = _rgb_only_copy(sample_dir, tmp_path / "seq", 6)
    ckpt = _constant_depth_checkpoint(tmp_path / "const.pt", 1.7)
    cfg = load_config(None, ["dataset.rgb_only=true", f"mono_depth.checkpoint='{ckpt}'", "output.plot=false",
                             "map.kind='points'", "map.frame_stride=5", "loops.enabled=false"])
    res = run_sequence(seq_dir, tmp_path / "out", cfg, map_path=tmp_path / "map.ply")
    d = res.report["depth"]
    assert d["source"] == "predicted" and d["checkpoint"] == str(ckpt)
    assert d["n_predicted"] == 6  # every frame, while tracking (the map, written afterwards, predicts again)
    assert "depth predicted" in (tmp_path / "out" / "report.md").read_text()
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "map.ply")).points)
    # Frame 0 is the world frame: its points lie on the plane z = 1.7 m.
    assert len(pts) > 0 and np.median(np.abs(pts[:, 2] - 1.7)) < 0.2


@pytest.mark.skipif(not BUNDLED_DEPTH_CHECKPOINT.is_file(), reason="no bundled depth checkpoint")
def test_cli_run_rgb_only_end_to_end(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    seq_dir = _rgb_only_copy(sample_dir, tmp_path / "seq", 8)
    out = tmp_path / "out"
    assert main(["run", str(seq_dir), "--out", str(out), "--rgb-only", "-q"]) == 0
    assert "8 frames" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["n_frames"] == 8 and report["depth"]["source"] == "predicted"
    assert report["depth"]["checkpoint"] == str(BUNDLED_DEPTH_CHECKPOINT)
    assert report["metrics"]["optimized"]["n_matched"] == 8
    assert 'rgb_only = true' in (out / "config.toml").read_text()
    # Without --rgb-only the same folder is a one-line error naming depth.txt.
    assert main(["run", str(seq_dir), "--out", str(tmp_path / "out2"), "-q"]) == 1
    assert "depth.txt" in capsys.readouterr().err
