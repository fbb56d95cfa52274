"""Training loop tests on the bundled synthetic sample at a tiny resolution (64x48, batch 2, a few steps)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cemslam.cli import main
from cemslam.errors import ConfigError
from cemslam.geometry.lie import se3_inv, se3_log
from cemslam.train.flow import PairDataset, TrainConfig, evaluate_rpe, load_train_config, train

TINY = ["width=64", "height=48", "batch_size=2", "val_max_pairs=4", "torch_threads=1", "val_every=2",
        "ckpt_every=2", "train_range=[0, 20]", "val_range=[50, 60]", 'range_unit="frame"']


def _cfg(*extra: str) -> TrainConfig:
    return load_train_config(None, TINY + list(extra))


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_train_writes_outputs(sample_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    res = train([sample_dir], run, _cfg("steps=3"), progress=False)
    assert res["step"] == 3
    for name in ("checkpoint_last.pt", "metrics.csv", "curves.png", "config.toml"):
        assert (run / name).is_file(), name
    rows = _rows(run)
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    assert rows[-1]["val_trans_rmse_m"] and np.isfinite(float(rows[-1]["val_rot_rmse_deg"]))
    assert all(np.isfinite(float(r["total"])) for r in rows)
    ckpt = torch.load(run / "checkpoint_last.pt", weights_only=False)
    assert ckpt["step"] == 3 and {"model", "optimizer", "config", "rng"} <= set(ckpt)
    # config.toml round-trips through the loader.
    assert load_train_config(run / "config.toml") == _cfg("steps=3")


def test_resume_equals_uninterrupted_run(sample_dir: Path, tmp_path: Path) -> None:
    full = train([sample_dir], tmp_path / "full", _cfg("steps=4"), progress=False)
    train([sample_dir], tmp_path / "part", _cfg("steps=2"), progress=False)
    res = train([sample_dir], tmp_path / "part", _cfg("steps=4"), resume=True, progress=False)
    assert res["step"] == 4
    assert [int(r["step"]) for r in _rows(tmp_path / "part")] == [1, 2, 3, 4]
    a = torch.load(tmp_path / "full" / "checkpoint_last.pt", weights_only=False)
    b = torch.load(tmp_path / "part" / "checkpoint_last.pt", weights_only=False)
    assert b["step"] == 4
    for k, v in a["model"].items():
        torch.testing.assert_close(b["model"][k], v, rtol=0, atol=1e-6)
    assert b["optimizer"]["state"][0]["step"] == a["optimizer"]["state"][0]["step"] == 4
    assert full["losses"]["total"] == pytest.approx(res["losses"]["total"], abs=1e-6)


def test_resume_without_checkpoint_is_config_error(sample_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        train([sample_dir], tmp_path / "none", _cfg("steps=1"), resume=True, progress=False)


def test_no_leakage_and_fraction_ranges(sample_dir: Path) -> None:
    cfg = TrainConfig(width=64, height=48, gaps=[1, 3])
    tr = PairDataset([sample_dir], 64, 48, cfg.train_range, cfg.range_unit, cfg.gaps)
    va = PairDataset([sample_dir], 64, 48, cfg.val_range, cfg.range_unit, [1])
    assert tr.ranges == [(0, 45)] and va.ranges == [(45, 60)]
    train_frames = {f for _, i, j in tr.pairs for f in (i, j)}
    val_frames = {f for _, i, j in va.pairs for f in (i, j)}
    assert max(train_frames) == 44 and min(val_frames) == 45 and not train_frames & val_frames
    assert len(tr) == 44 + 42 and len(va) == 14
    with pytest.raises(ValueError):
        TrainConfig(train_range=[0.0, 0.8], val_range=[0.75, 1.0])


def test_supervised_fraction_count_and_determinism(sample_dir: Path) -> None:
    def ds(f: float, seed: int = 0) -> PairDataset:
        return PairDataset([sample_dir], 64, 48, [0, 40], "frame", [1], supervised_fraction=f, seed=seed)

    assert len(ds(0.0).supervised_frames) == 0
    assert len(ds(0.25).supervised_frames) == round(0.25 * 39)
    assert len(ds(1.0).supervised_frames) == 39
    assert ds(0.25).supervised_frames == ds(0.25).supervised_frames
    assert ds(0.25).supervised_frames != ds(0.25, seed=1).supervised_frames
    d = ds(0.25)
    flags = [d[k]["supervised"] for k in range(len(d))]
    assert sum(flags) == 10


def test_pair_item_shapes_and_ground_truth(sample_dir: Path) -> None:
    d = PairDataset([sample_dir], 64, 48, [0, 10], "frame", [2])
    item = d[3]
    assert item["rgb0"].shape == (3, 48, 64) and item["rgb0"].dtype == torch.float32
    assert 0.0 <= float(item["rgb0"].min()) and float(item["rgb1"].max()) <= 1.0
    assert item["inv_depth0"].shape == (1, 48, 64) and item["depth_valid0"].shape == (1, 48, 64)
    assert torch.all((item["inv_depth0"] > 0) == (item["depth_valid0"] > 0))
    assert item["has_gt"] and (item["i"], item["j"]) == (3, 5)
    # Intrinsics scaled from 292.5 292.5 160 120 at 320x240 to 64x48 (factor 0.2, c -> (c + 0.5) * 0.2 - 0.5).
    torch.testing.assert_close(item["intrinsics"], torch.tensor([58.5, 58.5, 31.6, 23.6]))
    T = item["T_cur_ref"].double().numpy()
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)


class _OraclePose(torch.nn.Module):
    """Returns a fixed twist per call (the exact ground truth of the batch, set by the test)."""

    def __init__(self) -> None:
        super().__init__()
        self.twists: list[torch.Tensor] = []

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        return self.twists.pop(0)


def test_evaluate_rpe_is_zero_for_exact_twist_and_motion_for_identity(sample_dir: Path) -> None:
    cfg = TrainConfig(network="posenet", width=64, height=48, batch_size=4)
    d = PairDataset([sample_dir], 64, 48, [0, 5], "frame", [1])
    gt = [d[k]["T_cur_ref"].double().numpy() for k in range(len(d))]
    oracle = _OraclePose()
    oracle.twists = [torch.tensor(np.stack([se3_log(T) for T in gt]), dtype=torch.float32)]
    assert evaluate_rpe(oracle, cfg, d, torch.device("cpu"))["trans_rmse_m"] < 1e-5
    oracle.twists = [torch.zeros(4, 6)]
    res = evaluate_rpe(oracle, cfg, d, torch.device("cpu"))
    motion = [np.linalg.norm(se3_inv(T)[:3, 3]) for T in gt]
    assert res["trans_rmse_m"] == pytest.approx(float(np.sqrt(np.mean(np.square(motion)))), rel=1e-4)


def test_posenet_trains_with_supervision(sample_dir: Path, tmp_path: Path) -> None:
    res = train([sample_dir], tmp_path / "pose", _cfg("steps=2", 'network="posenet"', "supervised_fraction=1.0"),
                progress=False)
    rows = _rows(tmp_path / "pose")
    assert res["step"] == 2 and rows[0]["warp"] and float(rows[0]["trans"]) > 0
    assert res["n_supervised_frames"] == 19


def test_cli_train_and_resume(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "cli"
    args = ["train", str(sample_dir), "--out", str(run), "-q"] + [a for kv in TINY for a in ("--set", kv)]
    assert main(args + ["--steps", "1", "--supervised-fraction", "0.5"]) == 0
    assert main(args + ["--steps", "2", "--supervised-fraction", "0.5", "--resume"]) == 0
    assert "to step 2" in capsys.readouterr().out
    assert main(args + ["--steps", "1", "--set", "nope=1"]) == 1
    assert "unknown config key" in capsys.readouterr().err


def _gloo_available() -> bool:
    try:
        import torch.distributed as dist

        return dist.is_available() and dist.is_gloo_available()
    except Exception:  # pragma: no cover - exotic torch builds
        return False


@pytest.mark.skipif(not _gloo_available(), reason="torch.distributed with gloo is not available")
def test_torchrun_two_processes(sample_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "cemslam",
           "train", str(sample_dir), "--out", str(run), "--steps", "2", "-q"] + [a for kv in TINY for a in ("--set", kv)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    ckpt = torch.load(run / "checkpoint_last.pt", weights_only=False)
    assert ckpt["step"] == 2
    assert [int(r["step"]) for r in _rows(run)] == [1, 2]


def test_sequence_without_ground_truth_gives_identity(sample_dir: Path, tmp_path: Path) -> None:
    seq = tmp_path / "nogt"
    seq.mkdir()
    for name in ("rgb.txt", "depth.txt", "calibration.txt"):
        (seq / name).write_text((sample_dir / name).read_text())
    for sub in ("rgb", "depth"):
        (seq / sub).symlink_to(sample_dir / sub)
    d = PairDataset([seq], 64, 48, [0, 4], "frame", [1], supervised_fraction=1.0)
    item = d[0]
    assert not item["has_gt"] and not item["supervised"] and not d.supervised_frames
    torch.testing.assert_close(item["T_cur_ref"], torch.eye(4))


def test_exported_checkpoint_drives_the_front_end(sample_dir: Path, tmp_path: Path) -> None:
    """train -> export -> `LearnedFlow` loads it safely (weights only) -> the pipeline runs with it."""
    from cemslam.config import load_config
    from cemslam.errors import ConfigError
    from cemslam.frontend.flow_learned import LearnedFlow
    from cemslam.slam.pipeline import run_sequence
    from cemslam.train.flow import export_checkpoint

    run = tmp_path / "run"
    train([sample_dir], run, _cfg("steps=2"), progress=False)
    with pytest.raises(ConfigError):
        LearnedFlow(run / "checkpoint_last.pt")  # training checkpoints carry RNG states: not weights-only
    model = export_checkpoint(run / "checkpoint_last.pt", tmp_path / "cemnet.pt")
    flow = LearnedFlow(model)
    assert (flow.width, flow.height) == (64, 48)
    cfg = load_config(None, ["frontend.method=cemnet", f"frontend.checkpoint={model}", "dataset.max_frames=6",
                             "output.plot=false"])
    res = run_sequence(sample_dir, tmp_path / "out", cfg)
    assert "cemnet" in res.report["frontend"]["name"] and len(res.raw) == 6


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"network": "raft"}, r"^network must be one of 'cemnet', 'cemnet2', 'posenet', got 'raft'$"),
    ({"width": 60}, r"^width and height must be divisible by 16 \(flownet/segnet levels\), got 60x128$"),
    ({"gaps": []}, r"^gaps must not be empty, got \[\]$"),
    ({"gaps": [1, 0]}, r"^gaps items must be >= 1, got \[1, 0\]$"),
    ({"train_range": [0.0]}, r"^train_range must have 2 items, got \[0\.0\]$"),
    ({"val_range": [-0.1, 0.5], "train_range": [0.5, 1.0]}, r"^val_range items must be >= 0"),
    ({"train_range": [0.0, 0.8]}, r"^train_range \[0\.0, 0\.8\] and val_range \[0\.75, 1\.0\] overlap$"),
    ({"lr": 0.0}, r"^lr must be > 0, got 0\.0$"),
    ({"supervised_fraction": 1.5}, r"^supervised_fraction must be in \[0, 1\], got 1\.5$"),
    ({"contrast": 1.0}, r"^contrast must be in \[0, 1\), got 1\.0$"),
    ({"gumbel_tau": 0.0}, r"^gumbel_tau must be > 0, got 0\.0$"),
    ({"frame_cache": 1}, r"^frame_cache must be >= 2, got 1$"),
    ({"device": "tpu"}, r"^device must be one of 'auto', 'cpu', 'cuda', got 'tpu'$"),
    ({"range_unit": "second"}, r"^range_unit must be one of 'fraction', 'frame', got 'second'$"),
])
def test_config_messages(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig(**kwargs)


def test_set_errors_are_one_line_config_errors() -> None:
    with pytest.raises(ConfigError, match=r"steps must be >= 0, got -1$") as e:
        load_train_config(None, ["steps=-1"])
    assert "\n" not in str(e.value)
    assert load_train_config(None, ['range_unit="frame"', "train_range=[0, 100]", "val_range=[100, 150]"]).val_range == [
        100, 150]


def test_init_from_a_cemnet2_checkpoint_loads_both_networks() -> None:
    """``init_checkpoint=bundled_cemnet2`` fine-tunes the shipped CeMNet^2: Net_OF and Net_SEG start from it; a CeMNet
    checkpoint gives Net_OF only."""
    from cemslam.frontend.flow_learned import BUNDLED_CEMNET2
    from cemslam.train.flow import build_model, init_flow_from_checkpoint

    cfg = _cfg('network="cemnet2"')
    shipped = torch.load(BUNDLED_CEMNET2, map_location="cpu", weights_only=False)["model"]
    model = build_model(cfg)
    seg_key = next(k for k in shipped if k.startswith("segnet."))
    assert not torch.equal(model.state_dict()[seg_key], shipped[seg_key])  # (random initialisation)
    init_flow_from_checkpoint(model, "bundled_cemnet2")
    assert all(torch.equal(v, shipped[k]) for k, v in model.state_dict().items())
    fresh = build_model(cfg)
    before = fresh.state_dict()[seg_key].clone()
    init_flow_from_checkpoint(fresh, "bundled")
    assert torch.equal(fresh.state_dict()[seg_key], before)  # Net_SEG untouched by a flow-only checkpoint
    with pytest.raises(ConfigError, match="init_checkpoint not found"):
        init_flow_from_checkpoint(fresh, "no/such/file.pt")
