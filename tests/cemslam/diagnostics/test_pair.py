"""`cemslam viz` and `compute_pair`: every panel file, the twist convention, the layers of a pair with a mover,
the warp error, and one-line errors on bad input."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.cli import main
from cemslam.config import Config, load_dataclass
from cemslam.diagnostics.pair import VIZ_FRONTENDS, compute_pair
from cemslam.errors import ConfigError, DatasetError, FrameReadError
from cemslam.evaluation.viz import photometric_error
from cemslam.evaluation.viz_panels import OVERVIEW, PANEL_NAMES, SUMMARY
from cemslam.geometry.lie import se3_inv, se3_log
from cemslam.geometry.trajectory import read_tum
from cemslam.io.tum import TumSequence

CopySample = Callable[[Path, int], Path]  # the conftest fixture `copy_sample`


def _config(frontend: str = "classical") -> Config:
    return load_dataclass(Config, None, [f"frontend.method={frontend}"])


@pytest.fixture(scope="module")
def mover_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four 160x120 frames with one large, fast box (it covers ~5% of frame 0 and moves ~4 px in two frames)."""
    from cemslam.synth import SynthConfig, generate_sequence

    cfg = SynthConfig(width=160, height=120, n_frames=4, seed=7, moving_objects=1, moving_object_size_m=(0.35, 0.5),
                      moving_object_speed_mps=2.0, moving_object_freq_hz=(1.5, 2.5), mean_speed_mps=0.25, rgb_format="png")
    return generate_sequence(tmp_path_factory.mktemp("viz") / "mover", cfg)


def test_cli_writes_every_panel(sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "viz"
    assert main(["viz", str(sample_dir), "--frames", "3", "4", "--out", str(out)]) == 0
    for name in PANEL_NAMES:
        img = cv2.imread(str(out / f"{name}.png"))
        assert img is not None and img.shape == (240, 320, 3), name  # the working resolution of the 320x240 sample
        assert img.std() > 0, name  # not a blank image
    overview = cv2.imread(str(out / OVERVIEW))
    assert overview is not None and overview.shape[0] > 240 and overview.shape[1] > 5 * 320 // 2
    summary = json.loads((out / SUMMARY).read_text())
    assert summary["frames"] == [3, 4] and summary["frontend"] == "cemnet2"  # the default with the bundled checkpoint
    assert summary["size"] == [320, 240]
    assert "Net_SEG" in summary["layers"]
    assert summary["frontend_background_fit"] is False  # a static scene: one motion, no refit
    printed = capsys.readouterr().out
    assert "mean photometric error" in printed and str(out) in printed


def test_global_twist_is_the_camera_motion(sample_dir: Path) -> None:
    """A static scene: the global fit's twist is ``log(T_J_I)`` of the ground truth (scene motion in camera I)."""
    view = compute_pair(sample_dir, 0, 1, _config())
    gt = read_tum(sample_dir / "groundtruth.txt")
    k = np.searchsorted(gt.timestamps_s, TumSequence(sample_dir).timestamps_s[[0, 1]])
    xi = se3_log(se3_inv(gt.T_world_cam[k[1]]) @ gt.T_world_cam[k[0]])
    assert np.linalg.norm(xi[:3]) > 0.015 and np.degrees(np.linalg.norm(xi[3:])) > 1.0  # a motion to get right
    tw = view.twists["global"]
    assert np.linalg.norm(tw[:3] - xi[:3]) < 0.005
    assert np.degrees(np.linalg.norm(tw[3:] - xi[3:])) < 0.1
    assert view.fields["global"].shape == view.flow.shape == (240, 320, 2)
    assert view.frontend_twist is not None  # the front end's refined estimate: far closer than the first-order fit
    assert np.linalg.norm(view.frontend_twist[:3] - xi[:3]) < 0.0005
    assert np.degrees(np.linalg.norm(view.frontend_twist[3:] - xi[3:])) < 0.01


def test_static_layer_beats_the_global_fit_with_a_mover(mover_dir: Path) -> None:
    view = compute_pair(mover_dir, 0, 2, _config())
    assert "robust single fit" in view.layers
    truth = cv2.imread(str(sorted((mover_dir / "mask").glob("*.png"))[0]), cv2.IMREAD_GRAYSCALE) > 0
    iou = (view.dynamic & truth).sum() / (view.dynamic | truth).sum()
    assert iou > 0.5  # the outliers of the robust fit are the box
    for region in ("all", "static"):
        e = view.mean_errors[region]
        assert e["static"] <= e["global"], (region, e)
    assert view.mean_errors["static"]["static"] < 0.85 * view.mean_errors["static"]["global"]  # by a margin
    assert not np.allclose(view.twists["static"], view.twists["global"])


def test_cemnet2_shows_the_mask_carried_from_the_pair_before(mover_dir: Path) -> None:
    """Frames 2 -> 3: the pair 1 -> 2 carries its mask of the box to frame 2, as a run does; frame 0 has no pair
    before it. The caption's numbers are in the summary."""
    config = _config("cemnet2")
    first = compute_pair(mover_dir, 0, 1, config)
    assert first.carried is None and first.summary()["carried_fraction"] == 0.0
    view = compute_pair(mover_dir, 2, 3, config)
    assert view.carried is not None and view.carried.shape == view.flow.shape[:2]
    truth = cv2.imread(str(sorted((mover_dir / "mask").glob("*.png"))[2]), cv2.IMREAD_GRAYSCALE) > 0
    assert (view.carried & truth).sum() > 0.9 * truth.sum()  # the box, carried along the flow
    summary = view.summary()
    assert summary["carried_fraction"] > 0 and summary["left_out_fraction"] > 0
    assert summary["frontend_shift_sigma"] >= config.frontend.dynamic.min_shift_sigma  # so the mask stands
    assert summary["frontend_mask_dropped"] is False
    assert summary["frontend_motion_gain"] is None  # (a carried mask is not tested on the images again)
    no_carry = load_dataclass(Config, None, ["frontend.method=cemnet2", "frontend.dynamic.carry=false"])
    assert compute_pair(mover_dir, 2, 3, no_carry).carried is None


def test_photometric_error_of_a_known_shift() -> None:
    rng = np.random.default_rng(0)
    rgb_i = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    rgb_j = np.zeros_like(rgb_i)
    rgb_j[:, 2:] = rgb_i[:, :-2]  # the scene moved 2 px to the right
    flow = np.zeros((20, 30, 2), np.float32)
    flow[..., 0] = 2.0
    err = photometric_error(rgb_i, rgb_j, flow)
    assert np.isnan(err[:, -2:]).all()  # sampled beyond the right border
    assert np.allclose(err[:, :-2], 0.0, atol=1e-6)
    plain = photometric_error(rgb_i, rgb_j, np.zeros_like(flow))
    assert np.allclose(plain, np.abs(rgb_j.astype(float) - rgb_i).mean(axis=2) / 255, atol=1e-6)
    with pytest.raises(ValueError, match="flow"):
        photometric_error(rgb_i, rgb_j, flow[:, :5])


def test_bad_input_gives_one_line_errors(sample_dir: Path, tmp_path: Path, copy_sample: CopySample,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(DatasetError, match="frame J=60 out of range"):
        compute_pair(sample_dir, 0, 60, _config())
    with pytest.raises(DatasetError, match="frame I=-1 out of range"):
        compute_pair(sample_dir, -1, 2, _config())
    with pytest.raises(ConfigError, match="computes no flow"):
        compute_pair(sample_dir, 0, 1, _config("open3d_legacy"))
    seq = copy_sample(tmp_path / "seq", 3)
    depth_files = [ln.split()[1] for ln in (seq / "depth.txt").read_text().splitlines()]
    cv2.imwrite(str(seq / depth_files[0]), np.zeros((240, 320), np.uint16))
    with pytest.raises(DatasetError, match="no usable depth"):
        compute_pair(seq, 0, 1, _config())
    (seq / depth_files[1]).unlink()
    with pytest.raises(FrameReadError, match="depth file not found"):
        compute_pair(seq, 1, 2, _config())
    capsys.readouterr()
    assert main(["viz", str(seq), "--frames", "1", "2", "--out", str(tmp_path / "o"), "--frontend", "classical"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("cemslam: error:") and "depth file not found" in err and "\n" not in err
    assert not (tmp_path / "o").exists()



def test_viz_options() -> None:
    """--frontend offers the flow front ends of the registry; --config and --set as in every config command."""
    import argparse

    from cemslam.cli import build_parser
    from cemslam.frontend.registry import FRONT_ENDS

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices["viz"]
    opts = {flag: a for a in sub._actions for flag in a.option_strings}
    assert tuple(opts["--frontend"].choices) == VIZ_FRONTENDS == tuple(k.name for k in FRONT_ENDS if k.uses_flow)
    assert "open3d_legacy" not in VIZ_FRONTENDS
    assert (opts["--set"].dest, opts["--set"].metavar) == ("overrides", "KEY=VALUE") and "--config" in opts
