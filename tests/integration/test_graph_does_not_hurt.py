"""The pose graph does not make the front-end chain worse: a noisy synthetic sequence with exact ground truth.

3 mm depth noise is where a miscalibrated graph shows: the chain is accurate to under a millimetre per frame,
so a factor trusted more than it deserves (the keyframe model with the former 2 mm / 0.1 degree, a model that
drifts by half a voxel, one covariance constant for every sequence) pulls the trajectory away from it. The
defaults must keep the optimized ATE at or below the raw chain's and the per-frame RPE within 2 % of it.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from cemslam.config import load_config
from cemslam.slam.pipeline import run_sequence
from cemslam.synth import SynthConfig, generate_sequence

FORMER = ["frontend.covariance=inflated", "model.sigma_trans_m=0.002", "model.sigma_rot_deg=0.1",
          "model.integration_pixel_offset=0", "model.integration_voxel_offset=0", "model.min_fitness=0.3"]
"""The settings before the measured covariances and the calibrated, consistent model (docs/tuning/gating.md)."""


@pytest.fixture(scope="module")
def noisy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("noisy") / "seq",
                             SynthConfig(width=320, height=240, n_frames=80, seed=7, depth_noise_m=0.003))


def _scores(seq: Path, out: Path, overrides: list[str]) -> tuple[dict[str, float], dict[str, float]]:
    result = run_sequence(seq, out, load_config(None, ["output.plot=false", *overrides]))
    m = result.report["metrics"]
    return tuple({"ate": m[k]["ate"]["rmse"], "rpe_m": m[k]["rpe_per_frame"]["trans_m"]["rmse"],
                  "rpe_deg": m[k]["rpe_per_frame"]["rot_deg"]["rmse"]} for k in ("raw", "optimized"))


def test_defaults_do_not_hurt(noisy: Path, tmp_path: Path) -> None:
    raw, opt = _scores(noisy, tmp_path / "default", [])
    # Measured (runs are repeatable bit for bit): raw ATE 1.4 mm, optimized 1.1 mm; RPE 0.72 -> 0.61 mm, 0.013 -> 0.012 deg.
    assert opt["ate"] <= raw["ate"]
    assert opt["rpe_m"] <= 1.02 * raw["rpe_m"] and opt["rpe_deg"] <= 1.02 * raw["rpe_deg"]


def test_former_settings_did_hurt(noisy: Path, tmp_path: Path) -> None:
    """The same check fails with the former settings (so the test above can fail): 1.4 mm raw, 9.1 mm optimized."""
    raw, opt = _scores(noisy, tmp_path / "former", FORMER)
    assert opt["ate"] > 2 * raw["ate"]
