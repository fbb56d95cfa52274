"""Keyframe-model factors: register frames to a model fused from the earlier keyframes' depth.

Each keyframe is aligned to the model (`cemslam.backend.model_tracking.KeyframeModel`) and fused into it;
the aligned pose becomes a between-factor (``kind="model"``) from the last fused keyframe, so consecutive
model poses chain back through the model. With ``model.every_frame`` non-keyframe frames get such a factor
too (nothing is fused from them).
"""

from __future__ import annotations

import collections
import logging
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from cemslam.backend.model_tracking import KeyframeModel, ModelAlignment, ModelTrackingConfig
from cemslam.frontend.odometry import PreparedFrame
from cemslam.geometry.lie import se3_inv
from cemslam.slam.consistency import ChainGate
from cemslam.slam.depth import static_depth
from cemslam.slam.model_worker import ModelProcess

log = logging.getLogger(__name__)


class BetweenFactors(Protocol):
    """The part of `cemslam.backend.pose_graph.PoseGraph` that receives factors."""

    def add_between(self, i: int, j: int, T_i_j: np.ndarray, cov_v_omega: np.ndarray, kind: str = ...,
                    robust: bool = ...) -> None: ...


class ModelFactors:
    """The keyframe model of a run and the factors it adds to ``graph``.

    ``working_width`` (pixels, if known): the model is not even set up when it is below ``model.min_width``
    (saving Open3D's import); see `skipped`.
    """

    def __init__(self, config: ModelTrackingConfig, graph: BetweenFactors, working_width: int | None = None,
                 gate: ChainGate | None = None, worker_process: bool = False, worker_threads: int = 0) -> None:
        self.config = config
        self.worker_threads = worker_threads
        """Open3D threads in the worker process (0: Open3D's default)."""
        self.worker_process = worker_process and not config.every_frame
        """Run the model in a worker process (`cemslam.slam.model_worker`): keyframe k's alignment is sent at k and
        its factor added (and the keyframe fused) at the next keyframe (`join`). Not with ``every_frame``."""
        self.process: ModelProcess | None = None
        self._pending: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None  # (i, depth, K, T_pred) sent
        self.graph = graph
        self.gate = gate
        """Tests each alignment against the front-end chain before its factor enters the graph (None: no test)."""
        self.skipped: str | None = None
        """Why the model is not used (``model.min_width``), or None."""
        self.model: KeyframeModel | None = None
        """The model, made at the first keyframe it aligns (so a run imports Open3D then, not at start-up)."""
        self._to_make = config.enabled and (working_width is None or self.fits(working_width))
        self._last: tuple[int, np.ndarray] | None = None  # (keyframe, its T_world_cam when it was fused)
        self._report: dict[str, Any] | None = None  # kept when `release` frees the model
        self.alignments = 0
        self.rejects: collections.Counter[str] = collections.Counter()
        self.frame_alignments = 0  # non-keyframes aligned (model.every_frame)
        self.frame_rejects: collections.Counter[str] = collections.Counter()

    def fits(self, working_width: int) -> bool:
        """Whether the keyframe model is used at this working width (``model.min_width``); records why not."""
        if working_width >= self.config.min_width:
            return True
        self.skipped = f"working width {working_width} < model.min_width"
        log.info("keyframe model skipped: %s=%d", self.skipped, self.config.min_width)
        return False

    def align_keyframe(self, kf: PreparedFrame, T_world_cam_est: Sequence[np.ndarray]) -> None:
        """Register keyframe ``kf`` to the model of the earlier keyframes; add a model factor; fuse it in.

        The prediction is the last fused keyframe's model pose times the online motion since then
        (``T_world_cam_est``: (4, 4) per tracker frame). When the model sees too little of the frame, it is
        fused at the prediction (new ground); when the model disagrees with the front end (``"correction"``, or
        ``"inconsistent"``: rejected by the ``gate``) the keyframe is neither trusted nor fused.
        """
        if self.model is None and self.process is None and not self._to_make:
            return
        if not self.fits(kf.depth_m.shape[1]):  # (when the working width was not known up front)
            self.model, self._to_make = None, False
            return
        if self.worker_process:
            self._align_keyframe_in_process(kf, T_world_cam_est)
            return
        if self.model is None:
            self.model, self._to_make = KeyframeModel(self.config), False
        i = kf.index
        depth = static_depth(kf.depth_m, kf.dynamic_mask)
        if self._last is None:
            T_world_cam_fuse: np.ndarray | None = T_world_cam_est[i]
        else:
            res, T_world_cam_pred = self._factor(kf, depth, T_world_cam_est)
            T_world_cam_fuse = self._fusion_pose(res, self.model.last_reject, T_world_cam_pred)
        if T_world_cam_fuse is not None:
            self.model.integrate(depth, kf.intrinsics, T_world_cam_fuse)
            self._last = (i, T_world_cam_fuse)

    def _fusion_pose(self, res: ModelAlignment | None, reject: str | None, T_world_cam_pred: np.ndarray
                     ) -> np.ndarray | None:
        """Where a keyframe is fused after its alignment ``res`` (or rejection ``reject``), counting the outcome:
        at the aligned pose; at the prediction when the model sees too little of it (new ground: extend the model);
        None, not fused, when the model disagrees with the front end (``"correction"``, ``"inconsistent"``)."""
        if res is not None:
            self.alignments += 1
            return res.T_world_cam
        self.rejects[reject or "?"] += 1
        return None if reject in ("correction", "inconsistent") else T_world_cam_pred

    def _prediction(self, i: int, T_world_cam_est: Sequence[np.ndarray]) -> np.ndarray:
        """Frame ``i``'s predicted (4, 4) ``T_world_cam``: the last fused keyframe's model pose times the online motion
        since then. Callers check that a keyframe was fused."""
        assert self._last is not None
        j, T_world_camj_model = self._last
        return T_world_camj_model @ se3_inv(T_world_cam_est[j]) @ T_world_cam_est[i]

    def _add_factor(self, i: int, res: ModelAlignment) -> bool:
        """Add the model factor of frame ``i``'s alignment ``res`` from the last fused keyframe, unless the ``gate``
        rules it out; whether it was added."""
        assert self._last is not None
        j, T_world_camj_model = self._last
        T_j_i, cov = se3_inv(T_world_camj_model) @ res.T_world_cam, self.config.covariance_v_omega()
        if self.gate is not None:
            cov = self.gate.admit("model", j, i, T_j_i, cov)
            if cov is None:
                return False
        self.graph.add_between(j, i, T_j_i, cov, kind="model")
        return True

    def start(self) -> None:
        """Start the worker process now (``worker_process``), so that its imports overlap the first frames' tracking."""
        if self.worker_process and self.process is None and self._to_make:
            self.process, self._to_make = ModelProcess(self.config, self.worker_threads), False

    def _align_keyframe_in_process(self, kf: PreparedFrame, T_world_cam_est: Sequence[np.ndarray]) -> None:
        """`align_keyframe` with the model in the worker: the previous keyframe's alignment is joined first
        (its factor, then its fusion), then this keyframe's alignment is sent."""
        if self.process is None:
            self.process, self._to_make = ModelProcess(self.config, self.worker_threads), False
        self.join()
        i = kf.index
        depth = static_depth(kf.depth_m, kf.dynamic_mask)
        if self._last is None:
            self._integrate(depth, kf.intrinsics, i, T_world_cam_est[i])
            return
        T_world_cam_pred = self._prediction(i, T_world_cam_est)
        self.process.send_align(depth, kf.intrinsics, T_world_cam_pred)
        self._pending = (i, depth, kf.intrinsics, T_world_cam_pred)

    def _integrate(self, depth: np.ndarray, intrinsics: np.ndarray, i: int, T_world_cam: np.ndarray) -> None:
        assert self.process is not None
        self.process.send_integrate(depth, intrinsics, T_world_cam)
        self._last = (i, np.array(T_world_cam))

    def join(self) -> None:
        """The sent alignment (model in a worker process): add its factor, fuse its keyframe (as `align_keyframe`
        does at once with the model in this process). Nothing to do otherwise."""
        if self._pending is None or self.process is None or self._last is None:
            return
        i, depth, intrinsics, T_world_cam_pred = self._pending
        self._pending = None
        res, reject = self.process.receive("align")
        if res is not None and not self._add_factor(i, res):
            res, reject = None, "inconsistent"
        T_world_cam_fuse = self._fusion_pose(res, reject, T_world_cam_pred)
        if T_world_cam_fuse is not None:
            self._integrate(depth, intrinsics, i, T_world_cam_fuse)

    def align_frame(self, cur: PreparedFrame, kf_idx: int, T_world_cam_est: Sequence[np.ndarray]) -> None:
        """Register a non-keyframe frame to the model (``model.every_frame``): a model factor from its keyframe.

        Only when the frame's keyframe ``kf_idx`` is the model's last fused one (the factor stays inside the
        keyframe's segment of the pose graph); nothing is fused.
        """
        if self.model is None or self._last is None or self._last[0] != kf_idx:
            return
        res, _ = self._factor(cur, static_depth(cur.depth_m, cur.dynamic_mask), T_world_cam_est)
        if res is None:
            self.frame_rejects[self.model.last_reject or "?"] += 1
        else:
            self.frame_alignments += 1

    def _factor(self, frame: PreparedFrame, depth_m: np.ndarray, T_world_cam_est: Sequence[np.ndarray]
                ) -> tuple[ModelAlignment | None, np.ndarray]:
        """Align ``frame`` (its static depth ``depth_m``, (h, w) metres) to the model, predicted from the model's
        last fused keyframe and the online estimates; on success add the model factor from that keyframe. Callers
        check that the model exists and has fused a keyframe.

        Returns:
            ``(alignment or None when rejected (see `KeyframeModel.last_reject`), predicted (4, 4) T_world_cam)``.
        """
        T_world_cam_pred = self._prediction(frame.index, T_world_cam_est)
        res = self.model.align(depth_m, frame.intrinsics, T_world_cam_pred)
        if res is not None and not self._add_factor(frame.index, res):
            self.model.last_reject = "inconsistent"
            return None, T_world_cam_pred
        return res, T_world_cam_pred

    def report(self) -> dict[str, Any]:
        """What the keyframe model did (for ``report.json``): alignments, rejections, size."""
        if self._report is not None:  # (the model was freed by `release`)
            return self._report
        if self.model is None and self.process is None and not self._to_make:
            return {"enabled": False, **({"skipped": self.skipped} if self.skipped else {})}
        if self.process is not None and self.process.used:
            self.process.send_report()
            size = self.process.receive("report")
        elif self.process is not None:  # started, but no keyframe reached it: nothing to ask (nor to wait for)
            size = {"n_integrated": 0, "n_blocks": 0, "n_restarts": 0, "block_bytes": 0}
        else:
            m = self.model  # (None: enabled, but no keyframe aligned yet)
            size = {"n_integrated": m.n_integrated if m else 0, "n_blocks": m.n_blocks if m else 0,
                    "n_restarts": m.n_restarts if m else 0, "block_bytes": m.block_bytes if m else 0}
        return {"enabled": True, "voxel_m": self.config.voxel_m, "alignments": self.alignments,
                "rejected": dict(self.rejects), "keyframes_fused": size["n_integrated"],
                "every_frame": self.config.every_frame, "frames_aligned": self.frame_alignments,
                "frames_rejected": dict(self.frame_rejects),
                "blocks": size["n_blocks"], "restarts": size["n_restarts"], "block_bytes": size["block_bytes"],
                **({"worker_process": True} if self.process is not None else {})}

    def release(self) -> None:
        """Free the model; `report` keeps what it said."""
        if self.model is not None or self.process is not None or self._to_make:
            self._report = self.report()
            self.model, self._to_make = None, False
        if self.process is not None:
            self._pending = None
            self.process.close()
            self.process = None
