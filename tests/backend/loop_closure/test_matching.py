"""Tests of `cemslam.backend.loop_closure.matching` on synthetic descriptors and images (known answers)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cemslam.backend.loop_closure import KeyframeRecord, LoopClosureConfig, appearance_score, make_keyframe
from cemslam.backend.loop_closure.matching import backproject, mutual_matches, ratio_matches

K = np.array([100.0, 100.0, 15.5, 11.5])


def _record(desc: np.ndarray, index: int = 0) -> KeyframeRecord:
    return KeyframeRecord(index, None, None, K, np.zeros((len(desc), 2)), desc)


def _descriptors() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    desc_old = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    perm = rng.permutation(40)[:10]
    return desc_old, perm


def _texture(seed: int, h: int = 240, w: int = 320) -> np.ndarray:
    """A blocky random grey image (8-pixel blocks): many corners for ORB."""
    blocks = np.random.default_rng(seed).integers(0, 256, (h // 8, w // 8), dtype=np.uint8)
    return cv2.resize(blocks, (w, h), interpolation=cv2.INTER_NEAREST)


def test_ratio_matches_find_exact_copies() -> None:
    desc_old, perm = _descriptors()
    assert ratio_matches(desc_old[perm], desc_old, 0.8) == {k: int(perm[k]) for k in range(10)}
    assert ratio_matches(desc_old[:1], desc_old, 0.8) == {}  # fewer than 2 descriptors


def test_appearance_score_is_matches_over_the_larger_set() -> None:
    desc_old, perm = _descriptors()
    old, cur = _record(desc_old), _record(desc_old[perm], 1)
    assert appearance_score(old, cur) == pytest.approx(10 / 40)
    assert appearance_score(old, old) == 1.0
    assert appearance_score(old, _record(desc_old[:1], 2)) == 0.0
    unrelated = _record(np.random.default_rng(5).integers(0, 256, (40, 32), dtype=np.uint8), 3)
    assert appearance_score(old, unrelated) < 0.08


def test_mutual_matches_pairs_old_with_cur() -> None:
    desc_old, perm = _descriptors()
    pairs = mutual_matches(_record(desc_old), _record(desc_old[perm], 1), 0.8)
    assert pairs.shape == (10, 2)
    assert {tuple(p) for p in pairs.tolist()} == {(int(perm[k]), k) for k in range(10)}


def test_backproject_known_points_and_depth_edges() -> None:
    depth = np.full((24, 32), 2.0, np.float32)
    depth[:, 20:] = 3.0  # a depth edge between columns 19 and 20
    depth[2:5, 2:5] = 9.0  # beyond depth_max_m
    rec = KeyframeRecord(0, None, depth, K)
    uv = np.array([[10.0, 10.0], [19.6, 10.0], [3.0, 3.0], [25.2, 14.8]])
    pts, valid = backproject(rec, uv, LoopClosureConfig())
    assert valid.tolist() == [True, False, False, True]
    np.testing.assert_allclose(pts[0], [(10 - 15.5) / 100 * 2, (10 - 11.5) / 100 * 2, 2.0])
    np.testing.assert_allclose(pts[3], [(25.2 - 15.5) / 100 * 3, (14.8 - 11.5) / 100 * 3, 3.0])
    with pytest.raises(ValueError, match="neither a depth image"):
        backproject(KeyframeRecord(1, None, None, K), uv, LoopClosureConfig())


def test_make_keyframe_features_points_and_dropped_images() -> None:
    gray = _texture(0)
    depth = np.full(gray.shape, 2.0, np.float32)
    depth[0, 0] = np.nan  # cleaned to 0
    Kimg = np.array([300.0, 300.0, 160.0, 120.0])
    rec = make_keyframe(7, gray, depth, Kimg, n_features=500, config=LoopClosureConfig())
    n = len(rec.keypoints_uv)
    assert 100 <= n <= 500 and rec.descriptors.shape == (n, 32) and rec.descriptors.dtype == np.uint8
    assert rec.gray is not gray and np.array_equal(rec.gray, gray) and rec.depth_m[0, 0] == 0.0
    uv = rec.keypoints_uv.astype(np.float64)
    assert np.all((uv >= 0) & (uv < [320, 240]))
    inner = np.all((uv > 2) & (uv < [317, 237]), axis=1)  # away from the invalid corner pixel
    expected = np.stack([(uv[:, 0] - 160) / 300 * 2, (uv[:, 1] - 120) / 300 * 2, np.full(n, 2.0)], axis=1)
    np.testing.assert_allclose(rec.points_cam[inner], expected[inner].astype(np.float32), rtol=1e-6)
    stored = rec.points_cam.copy()
    rec.drop_images()
    assert rec.gray is None and rec.depth_m is None and np.array_equal(rec.points_cam, stored, equal_nan=True)
    lazy = make_keyframe(8, gray, depth, Kimg, n_features=500)
    assert lazy.points_cam is None
    lazy.drop_images()  # computes the points before freeing the depth
    np.testing.assert_allclose(lazy.points_cam[inner], stored[inner])


@pytest.mark.parametrize(
    ("gray", "depth", "intrinsics"),
    [(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.float32), K),
     (np.zeros((24, 32), np.float32), np.zeros((24, 32), np.float32), K),
     (np.zeros((24, 32), np.uint8), np.zeros((24, 31), np.float32), K),
     (np.zeros((24, 32), np.uint8), np.zeros((24, 32), np.uint16), K),
     (np.zeros((24, 32), np.uint8), np.zeros((24, 32), np.float32), np.array([0.0, 100.0, 15.5, 11.5]))],
)
def test_make_keyframe_rejects_bad_images(gray: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray) -> None:
    with pytest.raises(ValueError):
        make_keyframe(0, gray, depth, intrinsics)
