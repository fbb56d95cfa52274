"""The loop-closure keyframe database: stores keyframes with bounded memory and finds verified closures.

`LoopClosureDetector.detect` gates the stored keyframes by frame gap, estimated pose and appearance, verifies
the best candidates (`verify_pair`) and accepts those that agree with the current pose estimates.
"""

from __future__ import annotations

import logging

import numpy as np

from cemslam.backend.loop_closure.config import LoopClosureConfig
from cemslam.backend.loop_closure.matching import KeyframeRecord, appearance_score, forward_matches, make_keyframe
from cemslam.backend.loop_closure.pnp import LoopClosure, verify_pair
from cemslam.geometry.lie import check_pose, rotation_angle_deg, se3_inv

logger = logging.getLogger(__name__)


class LoopClosureDetector:
    """Stores keyframes (grey, depth, ORB features) and finds verified loop closures for a new keyframe.

    Typical use, once per new keyframe ``k``::

        rec = detector.add_keyframe(k, gray, depth_m, intrinsics)
        for lc in detector.detect(rec, estimates):          # estimates: {index: T_world_kf}
            graph.add_between(lc.i, lc.j, lc.T_i_j, lc.cov_v_omega, robust=True, kind="loop")

    Args:
        config: Settings (defaults if None).
    """

    def __init__(self, config: LoopClosureConfig | None = None) -> None:
        self.config = config or LoopClosureConfig()
        self._keyframes: dict[int, KeyframeRecord] = {}
        self._with_images: list[int] = []  # indices of the records that still hold images, oldest first
        self._nn: dict[int, tuple[float, int]] = {}  # index -> (place cost, index) of its nearest stored keyframe

    @property
    def keyframes(self) -> dict[int, KeyframeRecord]:
        """The stored keyframes by frame index (do not modify)."""
        return self._keyframes

    def __len__(self) -> int:
        return len(self._keyframes)

    def add_keyframe(self, index: int, gray: np.ndarray, depth_m: np.ndarray, intrinsics: np.ndarray,
                     T_world_kf: np.ndarray | None = None) -> KeyframeRecord:
        """Store a keyframe and compute its ORB features and their 3D points.

        Keeps memory bounded by the config: images of all but the ``keep_images`` most recent keyframes
        are dropped, and beyond ``max_keyframes`` the most redundant stored keyframe is forgotten.

        Args:
            index: Frame index (>= 0, not stored yet).
            gray: (H, W) uint8 grey image.
            depth_m: (H, W) float z-depth, metres, 0 = invalid.
            intrinsics: (4,) ``fx fy cx cy``, pixels.
            T_world_kf: (4, 4) current pose estimate (used by ``max_keyframes``; None: never dropped first).

        Returns:
            The stored `KeyframeRecord`.

        Raises:
            ValueError: On bad shapes/dtypes, a negative index or an index already stored.
        """
        if isinstance(index, (int, np.integer)) and int(index) in self._keyframes:
            raise ValueError(f"keyframe {index} is already stored")
        rec = make_keyframe(index, gray, depth_m, intrinsics, self.config.n_features, self.config)
        # Make room first, so the keyframes queried before (the previous current ones) may go, never this one.
        while 0 < self.config.max_keyframes <= len(self._keyframes):
            self._forget_most_redundant()
        if T_world_kf is not None:
            rec.T_world_kf = check_pose("T_world_kf", T_world_kf).copy()
        self._keyframes[rec.index] = rec
        self._with_images.append(rec.index)
        if self.config.max_keyframes > 0:
            self._track_place(rec)
        keep = self.config.keep_images
        while keep > 0 and len(self._with_images) > keep:
            old = self._keyframes.get(self._with_images.pop(0))
            if old is not None:
                old.drop_images()
        logger.debug("keyframe %d stored with %d ORB features", rec.index, len(rec.keypoints_uv))
        return rec

    def _place_cost(self, rec: KeyframeRecord, others: list[KeyframeRecord]) -> np.ndarray:
        """Pose distance (metres + viewing-direction angle / 45 deg) of ``rec`` to each of ``others``."""
        if rec.T_world_kf is None or not others:
            return np.full(len(others), np.inf)
        pos = np.stack([o.T_world_kf[:3, 3] if o.T_world_kf is not None else np.full(3, np.inf) for o in others])
        fwd = np.stack([o.T_world_kf[:3, 2] if o.T_world_kf is not None else np.zeros(3) for o in others])
        dist = np.linalg.norm(pos - rec.T_world_kf[:3, 3], axis=1)
        ang = np.degrees(np.arccos(np.clip(fwd @ rec.T_world_kf[:3, 2], -1.0, 1.0)))
        return np.where(np.isfinite(dist), dist + ang / 45.0, np.inf)

    def _track_place(self, rec: KeyframeRecord) -> None:
        """Update the nearest-neighbour place costs with the new record (O(stored) per keyframe)."""
        others = [r for r in self._keyframes.values() if r.index != rec.index]
        cost = self._place_cost(rec, others)
        best = (np.inf, -1)
        for o, c in zip(others, cost, strict=True):
            if c < self._nn.get(o.index, (np.inf, -1))[0]:
                self._nn[o.index] = (float(c), rec.index)
            if c < best[0]:
                best = (float(c), o.index)
        self._nn[rec.index] = best

    def _forget_most_redundant(self) -> None:
        """Drop the stored keyframe nearest in pose to another stored keyframe.

        Of the nearest pair the newer one goes (the older view keeps the larger loops); records whose
        nearest neighbour was dropped get theirs recomputed.
        """
        pairs = [(c, idx, nb) for idx, (c, nb) in self._nn.items() if idx in self._keyframes]
        if not pairs or not np.isfinite(min(pairs)[0]):
            victim = min(self._keyframes)
        else:
            _, a, b = min(pairs)
            victim = max(a, b) if b in self._keyframes else a
        del self._keyframes[victim]
        self._nn.pop(victim, None)
        if victim in self._with_images:
            self._with_images.remove(victim)
        stale = [idx for idx, (_, nb) in self._nn.items() if nb == victim]
        for idx in stale:
            rec = self._keyframes[idx]
            others = [r for r in self._keyframes.values() if r.index != idx]
            cost = self._place_cost(rec, others)
            k = int(np.argmin(cost)) if len(cost) else -1
            self._nn[idx] = (float(cost[k]), others[k].index) if k >= 0 else (np.inf, -1)
        logger.debug("keyframe %d forgotten by the loop detector (max_keyframes=%d)", victim, self.config.max_keyframes)

    def candidates(self, current: KeyframeRecord, T_world_kf_estimates: dict[int, np.ndarray]) -> list[tuple[int, float]]:
        """Candidate keyframes for ``current``: frame gap, pose-proximity and appearance gates.

        Args:
            current: The current keyframe.
            T_world_kf_estimates: Current estimates ``{index: T_world_kf (4, 4)}``; must hold ``current.index``
                when a pose gate is enabled; stored keyframes without an estimate are skipped then.

        Returns:
            ``[(index, appearance_score), ...]``, best score first, at most ``max_candidates``.

        Raises:
            ValueError: If a needed estimate is missing or not a finite (4, 4) matrix.
        """
        return [(idx, score) for idx, score, _ in self._scored_candidates(current, T_world_kf_estimates)]

    def _scored_candidates(self, current: KeyframeRecord, T_world_kf_estimates: dict[int, np.ndarray],
                           relocalize_before: int | None = None) -> list[tuple[int, float, dict[int, int]]]:
        """`candidates` with each candidate's `forward_matches` (verification reuses them)."""
        cfg = self.config
        if relocalize_before is not None:  # the estimate is a guess: the last keyframes before, no frame-gap/pose gate
            near = [(0.0, idx) for idx in sorted((i for i in self._keyframes if i < relocalize_before), reverse=True)]
            return self._score(current, near)
        gated = cfg.max_distance_m > 0 or cfg.max_angle_deg > 0
        T_w_cur = None
        if gated:
            if current.index not in T_world_kf_estimates:
                raise ValueError(f"T_world_kf_estimates has no estimate for the current keyframe {current.index}")
            T_w_cur = check_pose(f"estimate {current.index}", T_world_kf_estimates[current.index])
        old_idx = [idx for idx in self._keyframes if current.index - idx >= cfg.min_frame_gap]
        near: list[tuple[float, int]] = []  # (pose distance, index) of the keyframes passing the pose gate
        if T_w_cur is None:
            near = [(0.0, idx) for idx in old_idx]
        else:
            missing = [idx for idx in old_idx if idx not in T_world_kf_estimates]
            for idx in missing:
                logger.debug("loop %d-%d rejected: no pose estimate for %d", idx, current.index, idx)
            have = [idx for idx in old_idx if idx in T_world_kf_estimates]
            if have:
                try:
                    T_old = np.stack([np.asarray(T_world_kf_estimates[idx], dtype=np.float64) for idx in have])
                except ValueError:
                    T_old = np.zeros((0, 4, 4))
                if T_old.shape != (len(have), 4, 4) or not np.all(np.isfinite(T_old)):
                    for idx in have:  # name the bad one
                        check_pose(f"estimate {idx}", T_world_kf_estimates[idx])
                # Relative pose inv(T_old) @ T_cur, vectorised: distance of the centres, angle of R_old^T R_cur.
                dist = np.linalg.norm(T_old[:, :3, 3] - T_w_cur[:3, 3], axis=1)
                R_rel = np.einsum("nji,jk->nik", T_old[:, :3, :3], T_w_cur[:3, :3])
                cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
                ang = np.degrees(np.arccos(cos))
                ok = np.ones(len(have), dtype=bool)
                if cfg.max_distance_m > 0:
                    ok &= dist <= cfg.max_distance_m
                if cfg.max_angle_deg > 0:
                    ok &= ang <= cfg.max_angle_deg
                for k in np.flatnonzero(~ok):
                    logger.debug("loop %d-%d rejected by the pose gate: estimated %.2f m, %.1f deg", have[k],
                                 current.index, dist[k], ang[k])  # fmt: skip
                near = sorted((float(dist[k] + ang[k] / 45.0), have[k]) for k in np.flatnonzero(ok))
        return self._score(current, near)

    def _score(self, current: KeyframeRecord, near: list[tuple[float, int]]) -> list[tuple[int, float, dict[int, int]]]:
        """The appearance gate on the candidates ``near`` (``(rank key, index)``, in the order to check them)."""
        cfg = self.config
        if cfg.max_appearance_checks > 0 and len(near) > cfg.max_appearance_checks:
            logger.debug("loop candidates of %d: %d pass the pose gate, the nearest %d are scored", current.index,
                         len(near), cfg.max_appearance_checks)  # fmt: skip
            near = near[: cfg.max_appearance_checks]
        scored: list[tuple[int, float, dict[int, int]]] = []
        for _, idx in near:
            old = self._keyframes[idx]
            forward = forward_matches(old, current, cfg.ratio_test)
            score = appearance_score(old, current, cfg.ratio_test, forward)
            if score < cfg.min_appearance_score:
                logger.debug("loop %d-%d rejected: appearance score %.3f < %.3f", idx, current.index, score,
                             cfg.min_appearance_score)  # fmt: skip
                continue
            scored.append((idx, score, forward))
        scored.sort(key=lambda s: (-s[1], s[0]))
        for idx, score, _ in scored[cfg.max_candidates :]:
            logger.debug("loop %d-%d rejected: beyond max_candidates (score %.3f)", idx, current.index, score)
        return scored[: cfg.max_candidates]

    def detect(self, current: KeyframeRecord, T_world_kf_estimates: dict[int, np.ndarray],
               relocalize_before: int | None = None) -> list[LoopClosure]:
        """Find verified, plausible loop closures between ``current`` and older stored keyframes.

        Args:
            current: The current keyframe (normally the record `add_keyframe` just returned).
            T_world_kf_estimates: Current pose estimates ``{frame index: T_world_kf (4, 4)}`` (e.g. from the
                pose graph), used by the proximity gate and the jump check.
            relocalize_before: ``current`` comes after a tracking gap that started at this frame index, so its
                estimate is a guess: the ``max_appearance_checks`` most recent stored keyframes before the gap are
                the candidates, whatever their frame gap and estimated pose, and no jump check is made (appearance
                and PnP verification still decide).

        Returns:
            Accepted closures (``i`` = older, ``j`` = ``current.index``), best appearance first; empty when
            ``config.enabled`` is False.

        Raises:
            ValueError: If ``current`` is not a `KeyframeRecord`, or a needed estimate is missing / malformed.
        """
        if not isinstance(current, KeyframeRecord):
            raise ValueError(f"current must be a KeyframeRecord, got {type(current).__name__}")
        if not isinstance(T_world_kf_estimates, dict):
            raise ValueError(f"T_world_kf_estimates must be a dict, got {type(T_world_kf_estimates).__name__}")
        cfg = self.config
        if not cfg.enabled:
            return []
        jump_check = (cfg.max_translation_jump_m > 0 or cfg.max_rotation_jump_deg > 0) and relocalize_before is None
        if jump_check and current.index not in T_world_kf_estimates:
            raise ValueError(f"T_world_kf_estimates has no estimate for the current keyframe {current.index}")
        accepted: list[LoopClosure] = []
        for idx, _score, forward in self._scored_candidates(current, T_world_kf_estimates, relocalize_before):
            lc, reason = verify_pair(self._keyframes[idx], current, cfg, forward)
            if lc is None:
                logger.debug("loop %d-%d rejected: %s", idx, current.index, reason)
                continue
            if jump_check:
                if idx not in T_world_kf_estimates:
                    logger.debug("loop %d-%d rejected: no pose estimate for %d", idx, current.index, idx)
                    continue
                T_est = se3_inv(check_pose(f"estimate {idx}", T_world_kf_estimates[idx])) @ check_pose(
                    f"estimate {current.index}", T_world_kf_estimates[current.index]
                )
                D = se3_inv(T_est) @ lc.T_i_j
                dt = float(np.linalg.norm(lc.T_i_j[:3, 3] - T_est[:3, 3]))
                dr = rotation_angle_deg(D[:3, :3])
                if cfg.max_translation_jump_m > 0 and dt > cfg.max_translation_jump_m:
                    logger.debug("loop %d-%d rejected: translation jump %.3f m > %.3f m", idx, current.index, dt,
                                 cfg.max_translation_jump_m)  # fmt: skip
                    continue
                if cfg.max_rotation_jump_deg > 0 and dr > cfg.max_rotation_jump_deg:
                    logger.debug("loop %d-%d rejected: rotation jump %.2f deg > %.2f deg", idx, current.index, dr,
                                 cfg.max_rotation_jump_deg)  # fmt: skip
                    continue
            logger.info(
                "loop closure %d-%d accepted: %d inliers (%.0f %%), rms %.2f px, appearance %.3f",
                lc.i, lc.j, lc.n_inliers, 100.0 * lc.inlier_ratio, lc.rms_reproj_px, lc.appearance_score,
            )  # fmt: skip
            accepted.append(lc)
        return accepted
