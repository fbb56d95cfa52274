"""Keyframe records and ORB features for loop closure: detection, ratio-test matching, appearance, 3D points.

Pixels ``(u, v)`` = (column, row); camera frames pinhole, x right, y down, z forward; depths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from cemslam.backend.loop_closure.config import LoopClosureConfig


@dataclass
class KeyframeRecord:
    """A stored keyframe: images and ORB features only (no colour, no point cloud).

    Attributes:
        index: Frame index in the sequence (monotonic in time).
        gray: (H, W) uint8 grey image; None once dropped (``LoopClosureConfig.keep_images``).
        depth_m: (H, W) float32 z-depth, metres, 0 = invalid, registered to ``gray``; None once dropped.
        intrinsics: (4,) float64 ``fx fy cx cy``, pixels.
        keypoints_uv: (N, 2) ORB keypoint positions ``(u, v)`` = (column, row), pixels.
        descriptors: (N, 32) uint8 ORB descriptors (row k belongs to keypoint k); (0, 32) if none.
        points_cam: (N, 3) float32 keypoints back-projected with ``depth_m`` (camera frame, metres), NaN
            where the depth is unusable (see `LoopClosureConfig`); None: computed from ``depth_m`` on use.
        T_world_kf: (4, 4) pose estimate when stored (for ``max_keyframes``), or None.
    """

    index: int
    gray: np.ndarray | None
    depth_m: np.ndarray | None
    intrinsics: np.ndarray
    keypoints_uv: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2)))
    descriptors: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 32), dtype=np.uint8))
    points_cam: np.ndarray | None = field(repr=False, default=None)
    T_world_kf: np.ndarray | None = field(repr=False, default=None)

    def drop_images(self) -> None:
        """Free ``gray`` and ``depth_m`` (keeping the keypoints' 3D points, all PnP verification needs)."""
        if self.depth_m is not None and self.points_cam is None:
            self.points_cam = keypoint_points(self, LoopClosureConfig())
        self.gray = None
        self.depth_m = None



def check_images(
    gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gray = np.asarray(gray)
    depth = np.asarray(depth_m)
    K = np.asarray(intrinsics, dtype=np.float64)
    if gray.ndim != 2 or gray.dtype != np.uint8 or min(gray.shape) < 16:
        raise ValueError(f"gray must be an (H, W) uint8 image with H, W >= 16, got {gray.dtype} {gray.shape}")
    if depth.shape != gray.shape:
        raise ValueError(f"depth_m must have the shape of gray {gray.shape}, got {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth_m must be floating point metres, got {depth.dtype}")
    if K.shape != (4,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[1] <= 0:
        raise ValueError(f"intrinsics must be (4,) finite fx fy cx cy with fx, fy > 0, got {K.shape} {K.tolist()}")
    depth = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return np.ascontiguousarray(gray), depth, K


def make_keyframe(
    index: int, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray, n_features: int = 1000,
    config: LoopClosureConfig | None = None,
) -> KeyframeRecord:
    """Build a `KeyframeRecord` and compute its ORB features (and, with ``config``, their 3D points) once.

    Args:
        index: Frame index (>= 0).
        gray: (H, W) uint8 grey image (H, W >= 16).
        depth_m: (H, W) float z-depth, metres, 0 (or NaN) = invalid.
        intrinsics: (4,) ``fx fy cx cy``, pixels.
        n_features: ORB features to detect.
        config: depth rules for the keypoints' 3D points (``points_cam``); None leaves them to be computed
            on use.

    Returns:
        The record; ``gray``/``depth_m`` are copies, ``depth_m`` float32 with NaN/inf set to 0.

    Raises:
        ValueError: On a negative index or bad shapes/dtypes.
    """
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f"index must be a non-negative integer, got {index!r}")
    gray, depth, K = check_images(gray, depth_m, intrinsics)
    orb = cv2.ORB_create(nfeatures=int(n_features))
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        uv = np.zeros((0, 2))
        desc = np.zeros((0, 32), dtype=np.uint8)
    else:
        uv = np.array([kp.pt for kp in kps], dtype=np.float64).reshape(-1, 2)
    rec = KeyframeRecord(int(index), gray.copy(), depth.copy(), K.copy(), uv.astype(np.float32),
                         np.ascontiguousarray(desc))
    if config is not None:
        rec.points_cam = keypoint_points(rec, config)
    return rec


def keypoint_points(rec: KeyframeRecord, config: LoopClosureConfig) -> np.ndarray:
    """(N, 3) float32 3D points of ``rec``'s keypoints (NaN where unusable), from its depth image."""
    pts, valid = backproject(rec, np.asarray(rec.keypoints_uv, dtype=np.float64), config)
    pts = pts.astype(np.float32)
    pts[~valid] = np.nan
    return pts


def ratio_matches(desc_q: np.ndarray, desc_t: np.ndarray, ratio: float) -> dict[int, int]:
    """Query->train matches passing Lowe's ratio test, as ``{query_idx: train_idx}``.

    ``cv2.batchDistance`` is the brute-force search ``cv2.BFMatcher.knnMatch`` runs, without a ``DMatch`` object
    per descriptor (same matches, ties included).
    """
    if len(desc_q) < 2 or len(desc_t) < 2:
        return {}
    dist, nidx = cv2.batchDistance(desc_q, desc_t, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    keep = dist[:, 0] < ratio * dist[:, 1].astype(np.float64)
    return dict(zip(np.flatnonzero(keep).tolist(), nidx[keep, 0].tolist(), strict=True))


def forward_matches(old: KeyframeRecord, cur: KeyframeRecord, ratio_test: float) -> dict[int, int]:
    """``cur`` -> ``old`` descriptor matches passing the ratio test, ``{cur_idx: old_idx}``: what both
    `appearance_score` and `mutual_matches` start from (compute once, pass to both)."""
    return ratio_matches(cur.descriptors, old.descriptors, ratio_test)


def appearance_score(old: KeyframeRecord, cur: KeyframeRecord, ratio_test: float = 0.8,
                     forward: dict[int, int] | None = None) -> float:
    """Fraction of ORB descriptors of ``cur`` whose best match in ``old`` passes Lowe's ratio test.

    Args:
        old: Older keyframe.
        cur: Current keyframe.
        ratio_test: Lowe's ratio, in (0, 1].
        forward: `forward_matches` of the pair with ``ratio_test``, if already computed.

    Returns:
        Score in [0, 1] (matches over ``max(n_cur, n_old)``); 0 when either has fewer than 2 features.
    """
    if min(len(old.descriptors), len(cur.descriptors)) < 2:
        return 0.0
    n = max(len(old.descriptors), len(cur.descriptors))
    fwd = forward_matches(old, cur, ratio_test) if forward is None else forward
    return min(1.0, len(fwd) / n)


def mutual_matches(old: KeyframeRecord, cur: KeyframeRecord, ratio: float,
                   forward: dict[int, int] | None = None) -> np.ndarray:
    """(M, 2) int index pairs ``(old_idx, cur_idx)``: ratio test cur->old, and mutual best match old->cur.

    ``forward``: `forward_matches` of the pair with ``ratio``, if already computed.
    """
    fwd = forward_matches(old, cur, ratio) if forward is None else forward
    if not fwd:
        return np.zeros((0, 2), dtype=np.int64)
    _, best = cv2.batchDistance(old.descriptors, cur.descriptors, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
    best = best[:, 0]
    pairs = [(o, c) for c, o in fwd.items() if best[o] == c]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def backproject(old: KeyframeRecord, uv: np.ndarray, config: LoopClosureConfig) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3) in the old camera frame for keypoints ``uv`` (N, 2), and the (N,) validity mask."""
    if old.depth_m is None:
        raise ValueError(f"keyframe {old.index} has neither a depth image nor keypoint points")
    h, w = old.depth_m.shape
    col = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    z = old.depth_m[row, col].astype(np.float64)
    valid = (z >= config.depth_min_m) & (z <= config.depth_max_m) & (z > 0)
    # Depth edges: the 3x3 neighbourhood (invalid pixels count as a jump) must be consistent.
    kernel = np.ones((3, 3), np.uint8)
    d = old.depth_m
    d_max = cv2.dilate(d, kernel)
    d_min = cv2.erode(np.where(d > 0, d, np.float32(np.inf)).astype(np.float32), kernel)
    rng = d_max[row, col].astype(np.float64) - d_min[row, col].astype(np.float64)
    valid &= np.isfinite(rng) & (rng <= config.max_depth_jump_rel * np.maximum(z, 1e-9))
    fx, fy, cx, cy = old.intrinsics
    pts = np.stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z], axis=1)
    return pts, valid

