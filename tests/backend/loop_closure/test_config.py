"""Tests of `cemslam.backend.loop_closure.config`: the settings' ranges."""

from __future__ import annotations

import pytest

from cemslam.backend.loop_closure import LoopClosureConfig


def test_defaults_and_boundaries_are_valid() -> None:
    cfg = LoopClosureConfig()
    assert cfg.enabled and cfg.covariance == "pnp" and cfg.min_frame_gap == 30
    # The documented "0 disables" values and the inclusive ends of the ranges are accepted.
    LoopClosureConfig(max_distance_m=0, max_angle_deg=0, max_translation_jump_m=0, max_rotation_jump_deg=0,
                      max_appearance_checks=0, keep_images=0, max_keyframes=0, min_keyframes_between_closures=0,
                      min_frame_gap=1, min_inliers=6, min_appearance_score=1.0, min_inlier_ratio=0.0, ratio_test=1.0,
                      cov_inflation=1.0, covariance="fixed")  # fmt: skip


@pytest.mark.parametrize(
    "kwargs",
    [{"enabled": 1}, {"n_features": 9}, {"min_frame_gap": 0}, {"min_inliers": 5}, {"min_inliers": 40.0},
     {"max_candidates": True}, {"ratio_test": 0.0}, {"ratio_test": 1.01}, {"min_appearance_score": -0.1},
     {"min_inlier_ratio": float("nan")}, {"ransac_reproj_px": 0.0}, {"ransac_confidence": 1.0},
     {"ransac_confidence": 0.0}, {"depth_max_m": 0.1}, {"depth_min_m": float("inf")}, {"cov_inflation": 0.5},
     {"covariance": "bow"}, {"max_distance_m": -1.0}, {"max_keyframes": -1}, {"cov_sigma_rot_rad": "0.1"}],
)
def test_bad_values_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        LoopClosureConfig(**kwargs)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"n_features": 9}, r"^loops\.n_features must be >= 10, got 9$"),
    ({"ransac_confidence": 1.0}, r"^loops\.ransac_confidence must be in \(0, 1\), got 1\.0$"),
    ({"cov_inflation": 0.5}, r"^loops\.cov_inflation must be a finite number >= 1, got 0\.5$"),
    ({"max_distance_m": float("inf")}, r"^loops\.max_distance_m must be a finite number >= 0, got inf$"),
    ({"covariance": "bow"}, r"^loops\.covariance must be one of 'pnp', 'fixed', got 'bow'$"),
    ({"depth_max_m": 0.1}, r"^loops\.depth_max_m \(0\.1\) must exceed loops\.depth_min_m \(0\.1\)$"),
])
def test_messages_name_the_dotted_key(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        LoopClosureConfig(**kwargs)
