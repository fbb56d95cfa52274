"""Tests of `cemslam.backend.loop_closure` on the bundled synthetic room (exact ground truth).

The revisiting sequence plays ``samples/synth_room`` forward (frames 0..59, indices 0..59) and then backward
(index ``60 + m`` shows frame ``59 - m``), so the camera returns to where it started; reverse keyframes use
frames that are never forward keyframes, so no image is compared with itself.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from cemslam.backend.loop_closure import (
    KeyframeRecord,
    LoopClosureConfig,
    LoopClosureDetector,
    appearance_score,
    make_keyframe,
    verify_pair,
)
from cemslam.geometry.lie import rotation_angle_deg, se3_exp, se3_inv, se3_log
from cemslam.geometry.trajectory import read_tum
from cemslam.io.tum import TumSequence

FORWARD_KF = list(range(0, 60, 5))  # frames 0, 5, ..., 55 at indices 0, 5, ..., 55
REVERSE_FRAMES = list(range(57, -1, -5))  # frames 57, 52, ..., 2 at indices 60 + (59 - frame)


@dataclass
class _Room:
    """The sample sequence with its ground truth ``T_world_cam`` (N, 4, 4) and ``K`` (3, 3) pixels; each frame's
    images are read once."""

    seq: TumSequence
    T_world_cam: np.ndarray
    K: np.ndarray
    _images: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def images(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) uint8 grey image and (H, W) float32 depth in metres of ``frame``."""
        if frame not in self._images:
            f = self.seq.frame(frame)
            self._images[frame] = (cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY), f.depth_m)
        return self._images[frame]

    def record(self, index: int, frame: int) -> KeyframeRecord:
        """Keyframe ``index`` made of the images of ``frame``."""
        gray, depth = self.images(frame)
        return make_keyframe(index, gray, depth, self.K)


@pytest.fixture(scope="module")
def room(sample_dir: Path) -> _Room:
    """The bundled sample, shared by the tests of this module."""
    seq = TumSequence(sample_dir)
    return _Room(seq, read_tum(sample_dir / "groundtruth.txt").T_world_cam, seq.intrinsics.as_array())


def _errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ``inv(T_a) @ T_b``."""
    D = se3_inv(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])


def _run(room: _Room, config: LoopClosureConfig, revisit: bool, perturb: dict[int, np.ndarray] | None = None):
    """Feed keyframes to a detector with ground-truth estimates; returns (closures, {index: frame})."""
    poses, K = room.T_world_cam, room.K
    schedule = [(k, k) for k in FORWARD_KF]
    if revisit:
        schedule += [(60 + 59 - f, f) for f in REVERSE_FRAMES]
    det = LoopClosureDetector(config)
    estimates: dict[int, np.ndarray] = {}
    closures = []
    for index, frame in schedule:
        gray, depth = room.images(frame)
        rec = det.add_keyframe(index, gray, depth, K)
        estimates[index] = poses[frame] @ (perturb or {}).get(index, np.eye(4))
        closures += det.detect(rec, estimates)
    return closures, dict(schedule)


def test_verify_pair_recovers_ground_truth_relative_pose(room: _Room) -> None:
    poses = room.T_world_cam
    old, cur = room.record(10, 10), room.record(14, 14)
    lc, reason = verify_pair(old, cur, LoopClosureConfig())
    assert lc is not None, reason
    assert reason == "ok"
    assert (lc.i, lc.j) == (10, 14)
    dt, dr = _errors(se3_inv(poses[10]) @ poses[14], lc.T_i_j)
    assert dt < 0.01 and dr < 1.0, (dt, dr)
    assert lc.n_inliers >= 40 and 0.5 < lc.inlier_ratio <= 1.0
    assert 0.0 < lc.rms_reproj_px < 3.0
    cov = lc.cov_v_omega
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T)
    eig = np.linalg.eigvalsh(cov)
    assert eig[0] > 0
    # Plausible magnitudes: millimetres / milliradians, and the true error within ~4 sigma per axis.
    sig = np.sqrt(np.diag(cov))
    assert np.all(sig[:3] < 0.05) and np.all(sig[3:] < 0.02)
    err_twist = se3_inv(lc.T_i_j) @ (se3_inv(poses[10]) @ poses[14])
    assert np.all(np.abs(err_twist[:3, 3]) < 4 * sig[:3] + 1e-3)


def test_fixed_covariance_mode(room: _Room) -> None:
    cfg = LoopClosureConfig(covariance="fixed", cov_sigma_trans_m=0.03, cov_sigma_rot_rad=0.02)
    lc, _ = verify_pair(room.record(0, 0), room.record(3, 3), cfg)
    assert lc is not None
    assert np.allclose(np.diag(lc.cov_v_omega), [0.03**2] * 3 + [0.02**2] * 3)


def test_revisit_gets_accepted_closure_with_right_pose(room: _Room, caplog: pytest.LogCaptureFixture) -> None:
    poses = room.T_world_cam
    with caplog.at_level(logging.INFO, logger="cemslam.backend.loop_closure"):
        closures, frame_of = _run(room, LoopClosureConfig(), revisit=True)
    assert len(closures) >= 5
    assert any(lc.j >= 60 for lc in closures)  # closures on the way back, not only the forward pass' overlap
    for lc in closures:
        assert lc.j - lc.i >= 30
        T_gt = se3_inv(poses[frame_of[lc.i]]) @ poses[frame_of[lc.j]]
        dt, dr = _errors(T_gt, lc.T_i_j)
        # Wide baselines (up to 0.3 m / 24 deg, ~50 inliers) give a few cm; the covariance must cover it.
        assert dt < 0.07 and dr < 1.5, (lc.i, lc.j, dt, dr)
        delta = se3_log(se3_inv(lc.T_i_j) @ T_gt)
        assert delta @ np.linalg.solve(lc.cov_v_omega, delta) < 22.5, (lc.i, lc.j)  # chi2(6) 99.9 %
    # The return to the start (frame 2 at index 117) closes with a start keyframe, to about a centimetre.
    final = [lc for lc in closures if lc.j == 117 and lc.i in (0, 5)]
    assert final
    dt, dr = _errors(se3_inv(poses[frame_of[final[0].i]]) @ poses[2], final[0].T_i_j)
    assert dt < 0.015 and dr < 0.5
    assert any("loop closure" in r.getMessage() and r.levelno == logging.INFO for r in caplog.records)


def test_no_revisit_no_closure(room: _Room) -> None:
    # A tight proximity gate: the forward pass never comes back within 0.15 m of a keyframe 30 frames older
    # (closest such pair is 0.29 m apart), while the revisiting pass does.
    cfg = LoopClosureConfig(max_distance_m=0.15, max_angle_deg=10.0)
    closures, _ = _run(room, cfg, revisit=False)
    assert closures == []
    closures, _ = _run(room, cfg, revisit=True)
    assert closures


def test_unrelated_images_rejected(room: _Room) -> None:
    K = room.K
    rng = np.random.default_rng(0)
    old = room.record(0, 0)
    noise = make_keyframe(100, rng.integers(0, 256, (240, 320), dtype=np.uint8), np.full((240, 320), 2.0, np.float32), K)
    gray, depth = room.images(3)
    mirrored = make_keyframe(101, np.ascontiguousarray(gray[:, ::-1]), np.ascontiguousarray(depth[:, ::-1]), K)
    cfg = LoopClosureConfig()
    for cur in (noise, mirrored):
        lc, reason = verify_pair(old, cur, cfg)
        assert lc is None and reason != "ok"
        assert appearance_score(old, cur) < cfg.min_appearance_score
    # Through the detector (gates off, so only appearance/geometry decide): nothing accepted.
    det = LoopClosureDetector(LoopClosureConfig(max_distance_m=0, max_angle_deg=0, max_translation_jump_m=0,
                                                max_rotation_jump_deg=0))  # fmt: skip
    det.add_keyframe(0, *room.images(0), K)
    cur = det.add_keyframe(100, noise.gray, noise.depth_m, K)
    assert det.detect(cur, {}) == []


def test_jump_check_rejects_far_off_estimate(room: _Room) -> None:
    # Current-estimate errors inside the 1 m / 45 deg proximity gate but beyond the jump limits.
    cfg = LoopClosureConfig(max_translation_jump_m=0.1, max_rotation_jump_deg=5.0)
    # Drift-like errors growing with the index, so any two keyframes >= 30 apart disagree by >= 0.15 m / 6 deg.
    indices = FORWARD_KF + [60 + 59 - f for f in REVERSE_FRAMES]
    shift = {k: se3_exp(np.array([0.005 * k, 0.0, 0.0, 0.0, 0.0, 0.0])) for k in indices}
    assert _run(room, cfg, revisit=True, perturb=shift)[0] == []
    turn = {k: se3_exp(np.array([0.0, 0.0, 0.0, 0.0, np.radians(0.2 * k), 0.0])) for k in indices}
    assert _run(room, cfg, revisit=True, perturb=turn)[0] == []
    assert _run(room, cfg, revisit=True)[0]  # the same closures pass with accurate estimates


def test_disabled_detector_returns_nothing(room: _Room) -> None:
    closures, _ = _run(room, LoopClosureConfig(enabled=False), revisit=True)
    assert closures == []


def test_bad_inputs_raise_value_error(room: _Room) -> None:
    K = room.K
    gray, depth = room.images(0)
    with pytest.raises(ValueError):
        make_keyframe(0, np.stack([gray] * 3, axis=-1), depth, K)
    with pytest.raises(ValueError):
        make_keyframe(0, gray.astype(np.float32), depth, K)
    with pytest.raises(ValueError):
        make_keyframe(0, gray, depth[:-1], K)
    with pytest.raises(ValueError):
        make_keyframe(0, gray, depth, K[:3])
    with pytest.raises(ValueError):
        make_keyframe(-1, gray, depth, K)
    for bad in ({"min_frame_gap": 0}, {"ratio_test": 1.5}, {"max_distance_m": -1.0}, {"covariance": "nope"},
                {"min_inliers": 2.5}, {"ransac_reproj_px": 0.0}, {"min_appearance_score": float("nan")}):  # fmt: skip
        with pytest.raises(ValueError):
            LoopClosureConfig(**bad)
    det = LoopClosureDetector()
    rec = det.add_keyframe(0, gray, depth, K)
    with pytest.raises(ValueError):
        det.add_keyframe(0, gray, depth, K)
    with pytest.raises(ValueError):
        det.detect(rec, {})  # no estimate for the current keyframe
    with pytest.raises(ValueError):
        det.detect(rec, {0: np.eye(3)})
    with pytest.raises(ValueError):
        verify_pair(rec, rec)
    with pytest.raises(ValueError):
        verify_pair(rec, "not a record")  # type: ignore[arg-type]


def test_dropped_images_verify_from_keypoint_points(room: _Room) -> None:
    """An old keyframe without images (keep_images) verifies exactly as with them (stored 3D points)."""
    old, cur = room.record(10, 10), room.record(14, 14)
    full, _ = verify_pair(old, cur, LoopClosureConfig())
    gray, depth = room.images(10)
    slim = make_keyframe(10, gray, depth, room.K, config=LoopClosureConfig())
    slim.drop_images()
    assert slim.gray is None and slim.depth_m is None and slim.points_cam is not None
    lean, reason = verify_pair(slim, cur, LoopClosureConfig())
    assert full is not None and lean is not None, reason
    assert lean.n_inliers == full.n_inliers
    np.testing.assert_allclose(lean.T_i_j, full.T_i_j, atol=1e-5)


def test_detector_memory_bounds_and_redundant_place_forgotten(room: _Room) -> None:
    """keep_images and max_keyframes bound the stored keyframes; the newer of the closest pair goes."""
    poses, K = room.T_world_cam, room.K
    det = LoopClosureDetector(LoopClosureConfig(keep_images=2, max_keyframes=3))
    for index, frame in ((0, 0), (20, 20), (40, 40), (41, 40)):  # 41 shows the place of 40 again
        gray, depth = room.images(frame)
        det.add_keyframe(index, gray, depth, K, poses[frame])
    assert sorted(det.keyframes) == [0, 20, 41]  # 40 was made room for before 41 came in
    assert sum(r.gray is not None for r in det.keyframes.values()) <= 2
    # The keyframe being added is never the one forgotten, and loops are still found against the survivors.
    gray, depth = room.images(0)
    rec = det.add_keyframe(100, gray, depth, K, poses[0])
    assert 100 in det.keyframes and len(det) == 3
    closures = det.detect(rec, {0: poses[0], 100: poses[0]} | {k: poses[k] for k in det.keyframes if k not in (0, 100)})
    assert any(c.i == 0 for c in closures)
