"""Keyframe-model factors: when the model is used, what is fused where, which factor is added (a fake model)."""

from __future__ import annotations

import numpy as np
import pytest

from cemslam.backend.model_tracking import ModelAlignment, ModelTrackingConfig
from cemslam.frontend.odometry import PreparedFrame
from cemslam.geometry.lie import se3_exp, se3_inv
from cemslam.slam import model_factors
from cemslam.slam.model_factors import ModelFactors


class _Graph:
    def __init__(self) -> None:
        self.between: list[tuple[int, int, np.ndarray, str]] = []

    def add_between(self, i, j, T_i_j, cov_v_omega, kind="odometry", robust=False):  # noqa: ANN001, ANN201
        self.between.append((i, j, T_i_j, kind))


class _Model:
    """Stands in for `KeyframeModel`: ``align`` answers from a script (an offset, or a rejection)."""

    def __init__(self, config: ModelTrackingConfig) -> None:
        self.script: list[np.ndarray | str] = []
        self.fused: list[tuple[np.ndarray, np.ndarray]] = []
        self.last_reject: str | None = None
        self.n_integrated, self.n_blocks, self.n_restarts, self.block_bytes = 0, 3, 0, 24

    def align(self, depth_m, intrinsics, T_world_cam_pred):  # noqa: ANN001, ANN201
        answer = self.script.pop(0)
        if isinstance(answer, str):
            self.last_reject = answer
            return None
        self.last_reject = None
        return ModelAlignment(T_world_cam_pred @ answer, 0.9, 0.001, 0.0, 0.0)

    def integrate(self, depth_m, intrinsics, T_world_cam):  # noqa: ANN001, ANN201
        self.fused.append((depth_m, T_world_cam))
        self.n_integrated += 1


def _frame(index: int, width: int = 40) -> PreparedFrame:
    return PreparedFrame(np.zeros((30, width), np.uint8), np.ones((30, width), np.float32),
                         np.array([40.0, 40, 20, 15]), index=index)


def _T(x: float) -> np.ndarray:
    return se3_exp(np.array([x, 0.0, 0.0, 0.0, 0.0, 0.0]))


@pytest.fixture
def fake_model(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(model_factors, "KeyframeModel", _Model)


def test_skipped_below_min_width() -> None:
    mf = ModelFactors(ModelTrackingConfig(min_width=320), _Graph(), working_width=160)
    assert mf.model is None
    assert mf.report() == {"enabled": False, "skipped": "working width 160 < model.min_width"}
    assert ModelFactors(ModelTrackingConfig(enabled=False), _Graph(), 640).report() == {"enabled": False}


def test_keyframes_fused_and_factors_added(fake_model: None) -> None:
    graph = _Graph()
    mf = ModelFactors(ModelTrackingConfig(min_width=10), graph, working_width=None)
    est = [_T(0.0), _T(0.1), _T(0.2), _T(0.3)]
    mf.align_keyframe(_frame(0), est)  # the first keyframe: fused at its estimate, no factor
    assert graph.between == [] and len(mf.model.fused) == 1
    np.testing.assert_array_equal(mf.model.fused[0][1], est[0])

    offset = _T(0.01)  # the model moves the prediction 1 cm
    mf.model.script = [offset, "fitness", "correction"]
    mf.align_keyframe(_frame(2), est)
    (i, j, T_i_j, kind) = graph.between[0]
    assert (i, j, kind) == (0, 2, "model")
    np.testing.assert_allclose(T_i_j, se3_inv(est[0]) @ est[2] @ offset, atol=1e-12)
    np.testing.assert_allclose(mf.model.fused[1][1], est[2] @ offset, atol=1e-12)

    mf.align_keyframe(_frame(3), est)  # too little overlap: fused at the prediction (new ground), no factor
    assert len(graph.between) == 1 and len(mf.model.fused) == 3
    mf.align_keyframe(_frame(1), est)  # the model disagrees with the front end: neither trusted nor fused
    assert len(mf.model.fused) == 3
    report = mf.report()
    assert (report["alignments"], report["rejected"], report["keyframes_fused"]) == (1, {"fitness": 1,
                                                                                        "correction": 1}, 3)


def test_frames_aligned_only_from_the_last_fused_keyframe(fake_model: None) -> None:
    graph = _Graph()
    mf = ModelFactors(ModelTrackingConfig(min_width=10, every_frame=True), graph)
    est = [_T(0.0), _T(0.05), _T(0.1)]
    mf.align_keyframe(_frame(0), est)
    mf.align_frame(_frame(2), kf_idx=1, T_world_cam_est=est)  # another keyframe's segment: nothing
    assert graph.between == []
    mf.model.script = [np.eye(4), "empty"]
    mf.align_frame(_frame(1), kf_idx=0, T_world_cam_est=est)
    mf.align_frame(_frame(2), kf_idx=0, T_world_cam_est=est)
    assert [(i, j) for i, j, _, _ in graph.between] == [(0, 1)]
    assert len(mf.model.fused) == 1  # nothing fused from non-keyframes
    r = mf.report()
    assert (r["frames_aligned"], r["frames_rejected"]) == (1, {"empty": 1})


def test_release_keeps_the_report(fake_model: None) -> None:
    mf = ModelFactors(ModelTrackingConfig(min_width=10), _Graph())
    mf.align_keyframe(_frame(0), [np.eye(4)])
    before = mf.report()
    mf.release()
    assert mf.model is None and mf.report() == before and before["enabled"] is True


def test_narrow_frames_drop_the_model(fake_model: None) -> None:
    mf = ModelFactors(ModelTrackingConfig(min_width=100), _Graph())  # width unknown up front
    mf.align_keyframe(_frame(0, width=40), [np.eye(4)])
    assert mf.model is None and "40 < model.min_width" in mf.report()["skipped"]


def test_factors_inconsistent_with_the_chain_are_rejected(fake_model: None) -> None:
    """With a gate, an alignment that the front-end chain rules out adds no factor and is not fused."""
    from cemslam.config import GatingConfig
    from cemslam.slam.consistency import ChainGate

    graph = _Graph()
    gate = ChainGate(GatingConfig())
    cfg = ModelTrackingConfig(min_width=10)
    mf = ModelFactors(cfg, graph, gate=gate)
    est = [_T(0.0), _T(0.1), _T(0.2)]
    for k in (1, 2):
        gate.advance(se3_inv(est[k - 1]) @ est[k], np.diag([1e-6] * 6))  # the chain: 1 mm, 1 mrad per frame
    gate.keep(2)
    mf.align_keyframe(_frame(0), est)
    mf.model.script = [_T(0.05)]  # 5 cm off the chain
    mf.align_keyframe(_frame(2), est)
    assert graph.between == [] and len(mf.model.fused) == 1
    assert mf.report()["rejected"] == {"inconsistent": 1}
    assert gate.report()["rejected"] == {"model": 1}


class _Process:
    """Stands in for `ModelProcess`: the fake model behind the worker's request/reply protocol, served at once."""

    def __init__(self, config: ModelTrackingConfig, threads: int = 0) -> None:
        self.model = _Model(config)
        self.threads = threads
        self.replies: list[tuple[str, object]] = []
        self.used = False

    def send_align(self, depth_m, intrinsics, T_world_cam_pred):  # noqa: ANN001, ANN201
        self.used = True
        res = self.model.align(depth_m, intrinsics, T_world_cam_pred)
        self.replies.append(("align", (res, self.model.last_reject)))

    def send_integrate(self, depth_m, intrinsics, T_world_cam):  # noqa: ANN001, ANN201
        self.used = True
        self.model.integrate(depth_m, intrinsics, T_world_cam)
        self.replies.append(("integrate", None))

    def send_report(self) -> None:
        m = self.model
        self.replies.append(("report", {"n_integrated": m.n_integrated, "n_blocks": m.n_blocks,
                                        "n_restarts": m.n_restarts, "block_bytes": m.block_bytes}))

    def receive(self, name: str):  # noqa: ANN201
        while self.replies:
            kind, value = self.replies.pop(0)
            if kind == name:
                return value
        raise ValueError(name)

    def close(self) -> None:
        pass


def test_the_model_in_a_worker_adds_the_same_factors_one_keyframe_later(monkeypatch: pytest.MonkeyPatch) -> None:
    """``worker_process``: the same alignments, factors and fusions as the model in this process, in the same order;
    each keyframe's factor arrives at the next keyframe (or at `join`)."""
    monkeypatch.setattr(model_factors, "KeyframeModel", _Model)
    monkeypatch.setattr(model_factors, "ModelProcess", _Process)
    est = [_T(0.0), _T(0.1), _T(0.2), _T(0.3), _T(0.4)]
    script = [_T(0.01), "fitness", "correction", _T(-0.02)]
    runs = {}
    for worker_process in (False, True):
        graph = _Graph()
        mf = ModelFactors(ModelTrackingConfig(min_width=10), graph, worker_process=worker_process)
        for k in range(5):
            mf.align_keyframe(_frame(k), est)
            model = mf.process.model if worker_process else mf.model
            if k == 0:
                model.script = list(script)
            if worker_process and k == 1:
                assert graph.between == []  # keyframe 1's alignment is joined at keyframe 2
        mf.join()
        runs[worker_process] = (graph.between, model.fused, mf.report())
        mf.release()
    (b0, f0, r0), (b1, f1, r1) = runs[False], runs[True]
    assert [(i, j, kind) for i, j, _, kind in b1] == [(i, j, kind) for i, j, _, kind in b0] == [(0, 1, "model"),
                                                                                               (2, 4, "model")]
    for (_, _, T0, _), (_, _, T1, _) in zip(b0, b1, strict=True):
        np.testing.assert_allclose(T1, T0, atol=1e-12)
    assert len(f1) == len(f0) == 4  # keyframes 0, 1 (aligned), 2 (new ground), 4 (aligned); 3 disagreed
    for (_, T0), (_, T1) in zip(f0, f1, strict=True):
        np.testing.assert_allclose(T1, T0, atol=1e-12)
    keys = ("alignments", "rejected", "keyframes_fused", "blocks")
    assert {k: r1[k] for k in keys} == {k: r0[k] for k in keys} and r1["worker_process"] is True
