"""Tests of `cemslam.backend.loop_closure.database` (`LoopClosureDetector`) on synthetic textured planes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cemslam.backend.loop_closure import LoopClosureConfig, LoopClosureDetector
from cemslam.geometry.lie import se3_exp

K = np.array([300.0, 300.0, 160.0, 120.0])
DEPTH = np.full((240, 320), 2.0, np.float32)  # a fronto-parallel wall 2 m away


def _texture(seed: int) -> np.ndarray:
    blocks = np.random.default_rng(seed).integers(0, 256, (30, 40), dtype=np.uint8)
    return cv2.resize(blocks, (320, 240), interpolation=cv2.INTER_NEAREST)


def _at(x: float) -> np.ndarray:
    return se3_exp([x, 0.0, 0.0, 0.0, 0.0, 0.0])


def _detector(**kwargs: object) -> tuple[LoopClosureDetector, dict[int, np.ndarray]]:
    """Keyframes 0 (place A), 10 (A's image 3 m away), 20 (another image), 45 (A, too recent for 60), 60 (A)."""
    det = LoopClosureDetector(LoopClosureConfig(**kwargs))
    estimates = {0: _at(0.0), 10: _at(3.0), 20: _at(0.0), 45: _at(0.0), 60: _at(0.0)}
    for index, seed in ((0, 0), (10, 0), (20, 1), (45, 0), (60, 0)):
        det.add_keyframe(index, _texture(seed), DEPTH, K)
    return det, estimates


def test_candidates_apply_frame_gap_pose_and_appearance_gates() -> None:
    det, est = _detector()
    cur = det.keyframes[60]
    got = det.candidates(cur, est)
    assert [idx for idx, _ in got] == [0]  # 10: 3 m away; 20: another image; 45: only 15 frames older
    assert got[0][1] == 1.0  # the same image: every descriptor matches
    ungated, _ = _detector(max_distance_m=0, max_angle_deg=0)
    assert ungated.candidates(ungated.keyframes[60], {}) == [(0, 1.0), (10, 1.0)]  # ties: older first
    one, _ = _detector(max_distance_m=0, max_angle_deg=0, max_candidates=1)
    assert one.candidates(one.keyframes[60], {}) == [(0, 1.0)]


def test_detect_accepts_a_consistent_loop_and_rejects_a_jump() -> None:
    det, est = _detector()
    closures = det.detect(det.keyframes[60], est)
    assert [(lc.i, lc.j) for lc in closures] == [(0, 60)]
    np.testing.assert_allclose(closures[0].T_i_j, np.eye(4), atol=1e-6)
    # The current estimate 0.6 m off: inside the 1 m gate, beyond the 0.5 m jump limit.
    assert det.detect(det.keyframes[60], est | {60: _at(0.6)}) == []
    disabled, est = _detector(enabled=False)
    assert disabled.detect(disabled.keyframes[60], est) == []


def test_keep_images_and_max_keyframes_bound_memory() -> None:
    det = LoopClosureDetector(LoopClosureConfig(keep_images=2, max_keyframes=3))
    for index, x in ((0, 0.0), (1, 2.0), (2, 2.05), (3, 5.0)):  # 1 and 2 are the most redundant pair
        det.add_keyframe(index, _texture(index), DEPTH, K, _at(x))
    assert sorted(det.keyframes) == [0, 1, 3] and len(det) == 3  # the newer of the pair went
    with_images = sorted(i for i, r in det.keyframes.items() if r.gray is not None)
    assert with_images == [1, 3]  # 0 dropped its images when 2 came; 2 itself was forgotten
    assert all(r.points_cam is not None for r in det.keyframes.values())


def test_bad_inputs_raise() -> None:
    det, est = _detector()
    with pytest.raises(ValueError, match="already stored"):
        det.add_keyframe(0, _texture(0), DEPTH, K)
    with pytest.raises(ValueError, match="rotation"):
        det.add_keyframe(99, _texture(0), DEPTH, K, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="KeyframeRecord"):
        det.detect("60", est)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dict"):
        det.detect(det.keyframes[60], list(est.values()))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no estimate for the current keyframe 60"):
        det.detect(det.keyframes[60], {0: np.eye(4)})
    with pytest.raises(ValueError, match=r"estimate 60 must be a finite \(4, 4\) transform"):
        det.detect(det.keyframes[60], est | {60: np.eye(3)})
    with pytest.raises(ValueError, match=r"estimate 0 must be a finite \(4, 4\) transform"):
        det.candidates(det.keyframes[60], est | {0: np.full((4, 4), np.nan)})
