"""CLI tests of ``cemslam eval``: the two-file form unchanged, ``--ref GT EST ...`` in TUM and KITTI format with
plots, JSON and snippet ATE, and one-line errors."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from cemslam.cli import main
from cemslam.evaluation.metrics import evaluate
from cemslam.geometry.lie import make_T, so3_exp
from cemslam.geometry.trajectory import Trajectory, read_tum, write_kitti, write_tum

CliError = Callable[[list[str]], str]  # the conftest fixture `cli_error`

_PNG = b"\x89PNG\r\n\x1a\n"


def _trajectories(n: int = 50) -> tuple[Trajectory, list[Trajectory]]:
    """A ground truth at 10 Hz and three estimates with increasing (deterministic) noise."""
    k = np.arange(n)
    gt = Trajectory(500.0 + k / 10.0, np.stack([
        make_T(so3_exp([0.1 * np.sin(0.1 * i), 0.05 * i, 0.02]), [np.cos(0.1 * i), np.sin(0.13 * i), 0.01 * i])
        for i in k]))
    rng = np.random.default_rng(0)
    ests = []
    for sigma in (0.002, 0.01, 0.03):
        poses = gt.T_world_cam.copy()
        poses[:, :3, 3] += np.cumsum(rng.normal(scale=sigma, size=(n, 3)), axis=0)
        ests.append(Trajectory(gt.timestamps_s.copy(), poses))
    return gt, ests


def _write_all(root: Path, fmt: str) -> tuple[Path, list[Path]]:
    gt, ests = _trajectories()
    write = write_tum if fmt == "tum" else write_kitti
    paths = [root / "run_a" / "trajectory_optimized.txt", root / "run_b" / "trajectory_optimized.txt", root / "raw.txt"]
    write(root / "gt.txt", gt)
    for p, t in zip(paths, ests, strict=True):
        write(p, t)
    return root / "gt.txt", paths


@pytest.mark.parametrize("fmt", ["tum", "kitti"])
def test_eval_ref_several_estimates_with_plots(tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]) -> None:
    gt, ests = _write_all(tmp_path, fmt)
    js, plots = tmp_path / "cmp.json", tmp_path / "plots"
    rc = main(["eval", "--ref", str(gt), *map(str, ests), "--plot", str(plots), "--json", str(js), "--snippets", "5"])
    assert rc == 0
    out = capsys.readouterr().out
    names = ["run_a/trajectory_optimized", "run_b/trajectory_optimized", "raw"]
    table = [line for line in out.splitlines() if line.startswith("| ")]
    assert len(table) == 1 + 3 and [row.split("|")[1].strip() for row in table[1:]] == names
    assert "(x1.00)" in table[1] and "snippet ATE mean" in table[0]
    assert ("RPE/s trans RMSE" in table[0]) == (fmt == "tum")
    assert ("RPE per second not reported" in out) == (fmt == "kitti")
    res = json.loads(js.read_text())
    assert res["reference"] == {"path": str(gt), "format": fmt, "n_poses": 50}
    assert [e["name"] for e in res["estimates"]] == names
    assert res["rpe_per_second"] == (fmt == "tum") and res["snippets"] == 5
    ate_rmse = [e["summary"]["ate_rmse_m"] for e in res["estimates"]]
    assert ate_rmse[0] < ate_rmse[1] < ate_rmse[2]  # noise 2 mm < 1 cm < 3 cm per step
    assert res["estimates"][2]["ratio_to_first"]["ate_rmse_m"] == pytest.approx(ate_rmse[2] / ate_rmse[0])
    assert all(e["metrics"]["n_matched"] == 50 for e in res["estimates"])
    for name in ("ate_over_time.png", "trajectories_top.png"):
        data = (plots / name).read_bytes()
        assert data[:8] == _PNG and len(data) > 5000


def test_eval_two_file_form_is_unchanged(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gt, (est, *_) = _write_all(tmp_path, "tum")
    js = tmp_path / "m.json"
    assert main(["eval", str(est), str(gt), "--json", str(js), "--align", "sim3"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("50 of 50 poses matched ground truth (max difference 0.02 s); ATE alignment: sim3\n")
    assert "| metric | trajectory_optimized.txt |" in out
    assert json.loads(js.read_text()) == json.loads(json.dumps(evaluate(read_tum(est), read_tum(gt), align="sim3")))
    # With --plot the two-file form gives the comparison of its one estimate.
    assert main(["eval", str(est), str(gt), "--plot", str(tmp_path / "p")]) == 0
    assert "| estimate | matched |" in capsys.readouterr().out and (tmp_path / "p" / "ate_over_time.png").is_file()


def test_eval_mixed_formats_need_fps(tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_error: CliError) -> None:
    gt_traj, ests = _trajectories()
    write_kitti(tmp_path / "gt.kitti", gt_traj)
    est = Trajectory(ests[0].timestamps_s - 500.0, ests[0].T_world_cam)  # TUM clock starting at 0 s
    write_tum(tmp_path / "est.tum", est)
    err = cli_error(["eval", "--ref", str(tmp_path / "gt.kitti"), str(tmp_path / "est.tum")])
    assert "gt.kitti" in err and "--fps" in err
    assert main(["eval", "--ref", str(tmp_path / "gt.kitti"), str(tmp_path / "est.tum"), "--fps", "10"]) == 0
    assert "RPE/s trans RMSE" in capsys.readouterr().out
    err = cli_error(["eval", "--ref", str(tmp_path / "gt.kitti"), str(tmp_path / "gt.kitti"), "--delta-unit", "s"])
    assert "--fps" in err


def test_eval_bad_files_and_usage(tmp_path: Path, capsys: pytest.CaptureFixture[str], cli_error: CliError) -> None:
    gt, ests = _write_all(tmp_path, "kitti")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 2 3 4 5\n")
    err = cli_error(["eval", "--ref", str(gt), str(bad)])
    assert f"{bad}:2:" in err and "expected 12 fields" in err
    odd = tmp_path / "odd.txt"
    odd.write_text("1 2 3 4 5\n")
    err = cli_error(["eval", "--ref", str(gt), str(odd)])
    assert f"{odd}:1:" in err and "neither a TUM" in err
    (tmp_path / "file").write_text("")
    err = cli_error(["eval", "--ref", str(gt), str(ests[0]), "--plot", str(tmp_path / "file" / "plots")])
    assert "plot folder" in err
    with pytest.raises(SystemExit) as exc:
        main(["eval", str(ests[0]), str(ests[1]), str(gt)])  # three files need --ref
    assert exc.value.code == 2
    assert "--ref" in capsys.readouterr().err
