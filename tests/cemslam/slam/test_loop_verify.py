"""Dense loop verification: kept only where the front end agrees with the PnP pose (fake front end)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from cemslam.backend.loop_closure import LoopClosure
from cemslam.config import LoopRefinementConfig
from cemslam.frontend.odometry import Odometry, PreparedFrame, TrackingQuality
from cemslam.geometry.lie import se3_exp
from cemslam.slam.loop_verify import LoopVerifier

T_PNP = se3_exp(np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0]))


class _FrontEnd:
    """Answers ``track`` with ``T_PNP @ offset`` and the given inlier ratio (no flow: ``uses_flow`` False)."""

    uses_flow = False

    def __init__(self, offset: np.ndarray, inliers: float = 0.9, ok: bool = True) -> None:
        self.offset, self.inliers, self.ok = offset, inliers, ok
        self.prepared: list[int] = []

    def prepare_working(self, gray, depth_m, intrinsics, index, timestamp_s=0.0, rgb=None):  # noqa: ANN001, ANN201
        self.prepared.append(index)
        return PreparedFrame(gray, depth_m, intrinsics, index)

    def prepare(self, rgb, depth_m, intrinsics, index, timestamp_s=0.0):  # noqa: ANN001, ANN201
        self.prepared.append(-index)
        return PreparedFrame(rgb[..., 0], depth_m, intrinsics, index)

    def track(self, ref, cur, T_guess):  # noqa: ANN001, ANN201
        q = TrackingQuality(inlier_ratio=self.inliers, ok=self.ok, reason="" if self.ok else "diverged")
        return Odometry(T_guess @ self.offset, 2.0 * np.eye(6), q)


def _closure() -> LoopClosure:
    return LoopClosure(i=2, j=30, T_i_j=T_PNP, cov_v_omega=np.eye(6), n_inliers=50, inlier_ratio=0.7,
                       rms_reproj_px=1.0, appearance_score=0.4)


def _detector(images: bool = True) -> SimpleNamespace:
    rec = SimpleNamespace(gray=np.zeros((4, 4), np.uint8) if images else None, depth_m=np.ones((4, 4), np.float32),
                          intrinsics=np.array([4.0, 4, 2, 2]))
    return SimpleNamespace(keyframes={2: rec})


CUR = PreparedFrame(np.zeros((4, 4), np.uint8), np.ones((4, 4), np.float32), np.array([4.0, 4, 2, 2]), index=30)
CFG = LoopRefinementConfig(min_inlier_ratio=0.6, max_disagreement_m=0.15, max_disagreement_deg=8.0, cov_scale=3.0)


def test_agreeing_closure_gets_the_dense_pose() -> None:
    offset = se3_exp(np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0]))
    out = LoopVerifier(CFG, _FrontEnd(offset)).verify(_closure(), CUR, _detector())
    assert out is not None and (out.i, out.j, out.n_inliers) == (2, 30, 50)
    np.testing.assert_allclose(out.T_i_j, T_PNP @ offset)
    np.testing.assert_allclose(out.cov_v_omega, 6.0 * np.eye(6))  # the front end's covariance x cov_scale


@pytest.mark.parametrize("front_end", [
    _FrontEnd(se3_exp(np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]))),  # 0.2 m from the PnP pose
    _FrontEnd(se3_exp(np.array([0.0, 0.0, 0.0, 0.0, np.radians(9.0), 0.0]))),  # 9 degrees
    _FrontEnd(np.eye(4), inliers=0.5),  # too few inliers
    _FrontEnd(np.eye(4), ok=False),  # failed
    _FrontEnd(np.full((4, 4), np.nan)),  # "ok" but not finite (a numerical bug): never reaches the graph
])
def test_disagreeing_or_failed_closure_is_rejected(front_end: _FrontEnd) -> None:
    assert LoopVerifier(CFG, front_end).verify(_closure(), CUR, _detector()) is None


def test_dropped_images_are_read_again_or_the_closure_is_dropped() -> None:
    fe = _FrontEnd(np.eye(4))
    loader_calls: list[int] = []

    def load(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        loader_calls.append(k)
        return np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), np.array([4.0, 4, 2, 2])

    assert LoopVerifier(CFG, fe, load).verify(_closure(), CUR, _detector(images=False)) is not None
    assert loader_calls == [2] and fe.prepared == [-2]
    assert LoopVerifier(CFG, fe).verify(_closure(), CUR, _detector(images=False)) is None


def test_disabled_keeps_the_pnp_closure() -> None:
    c = _closure()
    off = LoopRefinementConfig(enabled=False)
    assert LoopVerifier(off, _FrontEnd(np.eye(4), ok=False)).verify(c, CUR, _detector()) is c
