"""CLI smoke tests on the bundled synthetic sample, and one-line errors on bad input."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from cemslam.cli import main
from cemslam.geometry.trajectory import read_tum

CopySample = Callable[[Path, int], Path]  # the conftest fixture `copy_sample`
CliError = Callable[[list[str]], str]  # the conftest fixture `cli_error`


def test_run_writes_every_output(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    rc = main(["run", str(sample_dir), "--out", str(out), "--max-frames", "25", "-q"])
    assert rc == 0
    for name in ("trajectory_raw.tum", "trajectory_optimized.tum", "report.json", "report.md", "trajectory.png",
                 "config.toml"):
        assert (out / name).is_file(), name
    assert not [p for p in out.iterdir() if p.name.startswith(".cemslam-partial")]
    raw, opt = read_tum(out / "trajectory_raw.tum"), read_tum(out / "trajectory_optimized.tum")
    assert len(raw) == len(opt) == 25
    report = json.loads((out / "report.json").read_text())
    assert report["n_frames"] == 25 and report["timing"]["fps"] > 0
    for name in ("raw", "optimized"):
        m = report["metrics"][name]
        assert m["n_matched"] == 25
        # Synthetic frames with exact depth: millimetre-level per-frame error.
        assert m["rpe_per_frame"]["trans_m"]["rmse"] < 0.002
        assert m["rpe_per_frame"]["rot_deg"]["rmse"] < 0.1
    assert report["backend"]["n_factors"]["keyframe"] > 0
    marg = report["keyframe_marginals"]
    assert len(marg) == report["keyframes"] and marg[0]["frame"] == 0
    # Uncertainty grows away from the prior on the first frame.
    assert sum(marg[-1]["sigma_trans_m"]) > sum(marg[0]["sigma_trans_m"])
    assert "| metric | raw | optimized |" in (out / "report.md").read_text()
    assert "frames/s" in capsys.readouterr().out


def test_eval_matches_the_run_report(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["run", str(sample_dir), "--out", str(out), "--max-frames", "12", "-q", "--set", "output.plot=false"]) == 0
    assert not (out / "trajectory.png").exists()
    js = tmp_path / "m.json"
    rc = main(["eval", str(out / "trajectory_raw.tum"), str(sample_dir / "groundtruth.txt"), "--json", str(js)])
    assert rc == 0
    res = json.loads(js.read_text())
    report = json.loads((out / "report.json").read_text())
    assert res["ate"]["rmse"] == pytest.approx(report["metrics"]["raw"]["ate"]["rmse"], abs=1e-6)
    assert "ATE rmse" in capsys.readouterr().out
    rc = main(["eval", str(out / "trajectory_raw.tum"), str(sample_dir / "groundtruth.txt"), "--delta", "3", "--delta-unit",
               "f", "--align", "sim3"])
    assert rc == 0
    assert "delta 3" in capsys.readouterr().out


def test_missing_folder_is_one_line(tmp_path: Path, cli_error: CliError) -> None:
    err = cli_error(["run", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert "nope" in err and "not found" in err


def test_bad_calibration_is_one_line(copy_sample: CopySample, tmp_path: Path, cli_error: CliError) -> None:
    seq = copy_sample(tmp_path / "seq", 4)
    (seq / "calibration.txt").write_text("300 300 160\n")
    err = cli_error(["run", str(seq), "--out", str(tmp_path / "o")])
    assert "calibration.txt" in err
    (seq / "calibration.txt").unlink()
    err = cli_error(["run", str(seq), "--out", str(tmp_path / "o")])
    assert "calibration.txt" in err and "--intrinsics" in err
    # ...and --intrinsics fixes it.
    assert main(["run", str(seq), "--out", str(tmp_path / "o"), "-q", "--intrinsics", "292.5 292.5 160 120"]) == 0


def test_unreadable_image_mid_run_is_skipped(copy_sample: CopySample,
        tmp_path: Path, cli_error: CliError) -> None:
    seq = copy_sample(tmp_path / "seq", 6)
    bad = sorted((seq / "rgb").iterdir())[4]
    bad.write_bytes(b"not an image")
    out = tmp_path / "o"
    assert main(["run", str(seq), "--out", str(out), "-q", "--set", "output.plot=false"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["n_frames"] == 5 and len(read_tum(out / "trajectory_raw.tum")) == 5
    (skipped,) = report["skipped_frames"]
    assert skipped["frame"] == 4 and bad.name in skipped["reason"]
    assert "skipped frames: 1" in (out / "report.md").read_text()
    # With skipping off the bad frame stops the run: one line naming the file, exit 1.
    err = cli_error(["run", str(seq), "--out", str(tmp_path / "o2"), "-q", "--set", "dataset.skip_bad_frames=false"])
    assert bad.name in err and "partial trajectory" in err


def test_no_timestamp_matches(copy_sample: CopySample, tmp_path: Path, cli_error: CliError) -> None:
    seq = copy_sample(tmp_path / "seq", 4)
    lines = (seq / "depth.txt").read_text().splitlines()
    shifted = [f"{float(ln.split()[0]) + 100:.6f} {ln.split()[1]}" for ln in lines]
    (seq / "depth.txt").write_text("\n".join(shifted) + "\n")
    err = cli_error(["run", str(seq), "--out", str(tmp_path / "o")])
    assert "no rgb.txt/depth.txt timestamps match" in err


def test_bad_override_is_one_line(sample_dir: Path, tmp_path: Path, cli_error: CliError) -> None:
    err = cli_error(["run", str(sample_dir), "--out", str(tmp_path / "o"), "--set", "frontend.nonsense=1"])
    assert "frontend.nonsense" in err


def test_console_script_help() -> None:
    res = subprocess.run([sys.executable, "-m", "cemslam.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "run" in res.stdout and "eval" in res.stdout


def test_run_with_the_bundled_cemnet_checkpoint(sample_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["run", str(sample_dir), "--out", str(out), "--max-frames", "8", "-q", "--frontend", "cemnet",
                 "--set", "output.plot=false"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["frontend"]["name"].startswith("cemnet")
    assert report["metrics"]["raw"]["rpe_per_frame"]["trans_m"]["rmse"] < 0.005


def test_missing_checkpoint_is_one_line(sample_dir: Path, tmp_path: Path, cli_error: CliError) -> None:
    err = cli_error(["run", str(sample_dir), "--out", str(tmp_path / "o"), "--frontend", "cemnet", "--set",
                    f"frontend.checkpoint={tmp_path / 'none.pt'}"])
    assert "none.pt" in err and "not found" in err


# --------------------------------------------------------------------------------------------------
# Config arguments and the front-end registry


def _subcommand(name: str) -> argparse.ArgumentParser:
    from cemslam.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def _option(command: str, flag: str) -> argparse.Action:
    return next(a for a in _subcommand(command)._actions if flag in a.option_strings)


@pytest.mark.parametrize(("command", "has_file"), [("run", True), ("train", True), ("train-depth", True),
                                                    ("bench", False)])
def test_every_config_command_has_the_same_config_args(command: str, has_file: bool) -> None:
    """--set (and --config where a command reads a file) are declared once, the same way everywhere."""
    s = _option(command, "--set")
    assert (s.dest, s.default, s.metavar) == ("overrides", [], "KEY=VALUE")
    assert any("--config" in a.option_strings for a in _subcommand(command)._actions) is has_file


def test_config_from_args_order() -> None:
    """A command's own ``before`` overrides yield to --set, its ``after`` overrides win over --set."""
    from cemslam.cli import _config_from_args
    from cemslam.config import Config

    args = argparse.Namespace(config=None, overrides=["dataset.stride=2", "dataset.start=4"])
    cfg = _config_from_args(Config, args, before=["dataset.stride=3", "dataset.max_frames=7"], after=["dataset.start=5"])
    assert (cfg.dataset.stride, cfg.dataset.max_frames, cfg.dataset.start) == (2, 7, 5)


def test_registry_is_the_single_list_of_front_ends(tmp_path: Path) -> None:
    """cli --frontend choices == registry names == OdometryConfig's accepted values == bench's front ends."""
    from cemslam import bench
    from cemslam.errors import CemslamError
    from cemslam.frontend.odometry import OdometryConfig
    from cemslam.frontend.registry import BENCH_DEFAULT, FRONT_ENDS, FRONTEND_METHODS
    from cemslam.validation import Choice, field_types

    names = tuple(k.name for k in FRONT_ENDS)
    assert FRONTEND_METHODS == names and len(set(names)) == len(names)
    assert tuple(_option("run", "--frontend").choices) == names
    assert tuple(_option("bench", "--scaling-frontend").choices) == names
    assert _option("bench", "--frontends").default == ",".join(BENCH_DEFAULT)
    (choice,) = field_types(OdometryConfig)["method"][1]
    assert isinstance(choice, Choice) and choice.options == names
    # bench accepts every registry name (it fails later, on the missing folder) and lists them all otherwise.
    with pytest.raises(CemslamError, match="sequence folder not found"):
        bench.run_bench([tmp_path / "none"], tmp_path / "b", list(names))
    with pytest.raises(CemslamError, match="choose from " + ", ".join(names)):
        bench.run_bench([tmp_path / "none"], tmp_path / "b", ["orbslam"])


def test_train_model_is_a_hidden_deprecated_spelling_of_network(caplog: pytest.LogCaptureFixture) -> None:
    """``cemslam train --model`` still chooses the network, with a warning; ``--help`` shows only ``--network``."""
    import logging

    from cemslam.cli import add_renamed_option, build_parser

    parser = build_parser()
    with caplog.at_level(logging.WARNING):
        args = parser.parse_args(["train", "d", "--out", "o", "--model", "posenet"])
    assert args.network == "posenet"
    assert any("--model is renamed --network" in r.getMessage() for r in caplog.records)
    assert parser.parse_args(["train", "d", "--out", "o"]).network is None
    train = next(a for a in parser._subparsers._group_actions[0].choices.values() if a.prog.endswith(" train"))
    assert "--network" in train.format_help() and "--model" not in train.format_help()
    # An append option (the benchmarks' --network NAME=CHECKPOINT): old and new spellings add up.
    p = argparse.ArgumentParser()
    p.add_argument("--network", action="append", default=[])
    add_renamed_option(p, "--model", "--network", append=True)
    assert p.parse_args(["--network", "a=x", "--model", "b=y"]).network == ["a=x", "b=y"]
