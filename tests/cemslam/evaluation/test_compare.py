"""Tests for cemslam.evaluation.compare: names, format checks, the multi-estimate table and JSON, and a
cross-check of several estimates against evo in TUM and KITTI format."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from cemslam.errors import TrajectoryError
from cemslam.evaluation.compare import Estimate, compare, format_comparison, read_inputs, unique_names
from cemslam.evaluation.metrics import ate, rpe
from cemslam.geometry.lie import make_T, se3_exp, so3_exp
from cemslam.geometry.trajectory import Trajectory, write_kitti, write_tum

TOL = 1e-6


def _gt(n: int = 60, hz: float = 10.0) -> Trajectory:
    """A smooth non-planar trajectory at ``hz``, timestamps from 1000 s."""
    k = np.arange(n)
    poses = np.stack([se3_exp([0.5 * np.sin(0.1 * i), 0.3 * np.cos(0.07 * i), 0.05 * i, 0.2 * np.sin(0.03 * i),
                               0.4 * np.cos(0.05 * i), 0.1 * np.sin(0.06 * i)]) for i in k])
    return Trajectory(1000.0 + k / hz, poses)


def _noisy(gt: Trajectory, seed: int, sigma_m: float, sigma_rad: float, scale: float = 1.0) -> Trajectory:
    """Random-walk noise on every pose, another world frame, a scale (deterministic)."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    dp = np.cumsum(rng.normal(scale=sigma_m, size=(n, 3)), axis=0)
    dw = np.cumsum(rng.normal(scale=sigma_rad, size=(n, 3)), axis=0)
    poses = gt.T_world_cam.copy()
    for k in range(n):
        poses[k, :3, :3] = poses[k, :3, :3] @ so3_exp(dw[k])
        poses[k, :3, 3] = scale * poses[k, :3, 3] + dp[k]
    return Trajectory(gt.timestamps_s.copy(), make_T(so3_exp([0.2, -0.5, 1.0]), [1.0, 2.0, -0.5]) @ poses)


def test_unique_names() -> None:
    assert unique_names(["a/x.tum", "b/y.txt"]) == ["x", "y"]
    assert unique_names(["out/run_a/trajectory_optimized.tum", "out/run_b/trajectory_optimized.tum", "z/raw.tum"]) == [
        "run_a/trajectory_optimized", "run_b/trajectory_optimized", "raw"]
    assert unique_names(["p/a/t.txt", "q/a/t.txt"]) == ["p/a/t", "q/a/t"]
    assert unique_names(["t.txt", "t.txt"]) == ["t", "t#2"]


def test_read_inputs_formats(tmp_path: Path) -> None:
    gt = _gt()
    write_tum(tmp_path / "gt.tum", gt)
    write_kitti(tmp_path / "gt.kitti", gt)
    write_kitti(tmp_path / "est.kitti", _noisy(gt, 1, 0.01, 0.01))
    write_tum(tmp_path / "est.tum", _noisy(gt, 2, 0.01, 0.01))
    tum = read_inputs(tmp_path / "gt.tum", [tmp_path / "est.tum"])
    assert tum.seconds and not tum.notes and tum.gt_fmt == "tum"
    kitti = read_inputs(tmp_path / "gt.kitti", [tmp_path / "est.kitti"])
    assert not kitti.seconds and "RPE per second not reported" in kitti.notes[0]
    np.testing.assert_array_equal(kitti.gt.timestamps_s, np.arange(len(gt)))
    assert read_inputs(tmp_path / "gt.kitti", [tmp_path / "est.kitti"], fps=10.0).seconds
    with pytest.raises(TrajectoryError, match=r"gt\.kitti is a KITTI file .* give --fps"):
        read_inputs(tmp_path / "gt.kitti", [tmp_path / "est.tum"])
    # With --fps the KITTI poses get seconds: they associate with TUM poses on the same clock.
    mixed = read_inputs(tmp_path / "gt.kitti", [tmp_path / "est.tum"], fps=10.0)
    assert mixed.seconds and [e.fmt for e in mixed.estimates] == ["tum"]


def test_compare_table_json_and_ratios() -> None:
    gt = _gt()
    ests = [Estimate("a", Path("a.tum"), "tum", _noisy(gt, 1, 0.005, 0.003)),
            Estimate("b", Path("b.tum"), "tum", _noisy(gt, 2, 0.02, 0.01)),
            Estimate("exact", Path("exact.tum"), "tum", gt)]
    result, ates = compare(gt, ests, gt_path="gt.tum", align="sim3", snippets=5)
    json.dumps(result)
    assert [e["name"] for e in result["estimates"]] == ["a", "b", "exact"] and set(ates) == {"a", "b", "exact"}
    a, b, exact = result["estimates"]
    assert a["summary"]["ate_rmse_m"] == pytest.approx(ate(ests[0].trajectory, gt, "sim3").stats.rmse, rel=1e-12)
    assert b["summary"]["rpe_frame_rot_deg"] == pytest.approx(rpe(ests[1].trajectory, gt).rot_deg.rmse, rel=1e-12)
    assert b["summary"]["rpe_second_trans_m"] == pytest.approx(rpe(ests[1].trajectory, gt, 1.0, "s").trans.rmse)
    for key, value in b["summary"].items():
        assert a["ratio_to_first"][key] == 1.0
        assert b["ratio_to_first"][key] == pytest.approx(value / a["summary"][key], rel=1e-12)
    assert b["ratio_to_first"]["ate_rmse_m"] > 1.5  # b is the noisier one
    assert exact["summary"]["ate_rmse_m"] < 1e-9 and exact["summary"]["snippet_ate_m"] < 1e-9
    assert a["metrics"]["snippet_ate"]["n_windows"] == len(gt) - 4
    assert result["snippets"] == 5 and result["rpe_per_second"] is True and result["align"] == "sim3"
    table = format_comparison(result)
    lines = table.splitlines()
    assert len(lines) == 2 + 3
    assert lines[0].startswith("| estimate | matched | ATE RMSE (m) | RPE/frame trans RMSE (m) |")
    assert "snippet ATE mean (m, SfMLearner)" in lines[0]
    assert lines[2].startswith("| a | 60/60 | ") and "(x1.00)" in lines[2]
    assert f"{b['summary']['ate_rmse_m']:.4f} (x{b['ratio_to_first']['ate_rmse_m']:.2f})" in lines[3]
    # A first estimate with zero error (exactly, without alignment): no ratio.
    result0, _ = compare(gt, [ests[2], ests[0]], align="none", per_second=False)
    assert result0["estimates"][0]["summary"]["ate_rmse_m"] == 0.0
    assert result0["estimates"][1]["ratio_to_first"]["ate_rmse_m"] is None
    assert result0["estimates"][0]["metrics"]["rpe_per_second"] is None
    assert "RPE/s" not in format_comparison(result0) and "snippet" not in format_comparison(result0)
    with pytest.raises(ValueError, match="unique"):
        compare(gt, [ests[0], ests[0]])
    with pytest.raises(ValueError, match="at least one"):
        compare(gt, [])


# --------------------------------------------------------------------------------------------------
# Cross-check against evo (a GPL test oracle, never imported by the package)
# --------------------------------------------------------------------------------------------------


def _check_stats(ours: dict, metric: object) -> None:
    evo_metrics = pytest.importorskip("evo.core.metrics")
    for name in ("rmse", "mean", "median", "std", "min", "max"):
        theirs = metric.get_statistic(getattr(evo_metrics.StatisticsType, name))  # type: ignore[attr-defined]
        assert abs(ours[name] - theirs) <= TOL, (name, ours[name], theirs)


@pytest.mark.parametrize("fmt", ["tum", "kitti"])
def test_several_estimates_match_evo(tmp_path: Path, fmt: str) -> None:
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core import sync
    from evo.tools import file_interface

    gt = _gt(80)
    ests = {"small": _noisy(gt, 3, 0.003, 0.002), "large": _noisy(gt, 4, 0.02, 0.01, scale=1.3),
            "drift": _noisy(gt, 5, 0.01, 0.004, scale=0.8)}
    write = write_tum if fmt == "tum" else write_kitti
    write(tmp_path / "gt.txt", gt)
    for name, t in ests.items():
        write(tmp_path / f"{name}.txt", t)
    inputs = read_inputs(tmp_path / "gt.txt", [tmp_path / f"{n}.txt" for n in ests])
    assert inputs.gt_fmt == fmt and inputs.seconds == (fmt == "tum")
    for align, correct_scale in (("se3", False), ("sim3", True)):
        result, _ = compare(inputs.gt, inputs.estimates, align=align, per_second=inputs.seconds)
        for entry in result["estimates"]:
            path = str(tmp_path / f"{entry['name']}.txt")
            if fmt == "tum":
                ref_e = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
                est_e = file_interface.read_tum_trajectory_file(path)
                ref_e, est_e = sync.associate_trajectories(ref_e, est_e, max_diff=0.02)
            else:
                ref_e = file_interface.read_kitti_poses_file(str(tmp_path / "gt.txt"))
                est_e = file_interface.read_kitti_poses_file(path)
            aligned = copy.deepcopy(est_e)
            _, _, s = aligned.align(ref_e, correct_scale=correct_scale)
            ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
            ape.process_data((ref_e, aligned))
            m = entry["metrics"]
            assert abs(m["ate"]["scale"] - s) <= TOL
            _check_stats(m["ate"], ape)
            for relation, key in ((evo_metrics.PoseRelation.translation_part, "trans_m"),
                                  (evo_metrics.PoseRelation.rotation_angle_deg, "rot_deg")):
                r = evo_metrics.RPE(relation, 1, evo_metrics.Unit.frames, all_pairs=False)
                r.process_data((ref_e, est_e))
                assert r.error.size == m["rpe_per_frame"]["n_pairs"]
                _check_stats(m["rpe_per_frame"][key], r)
            assert (m["rpe_per_second"] is None) == (fmt == "kitti")
