"""The refinement: its depth term under depth images captured apart from their colour images, and the photometric misfit
that compares two refinements (bundled sample)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cemslam.frontend.flow_stage import reference_points
from cemslam.frontend.odometry import PreparedFrame, RgbdOdometry
from cemslam.frontend.photometric_refinement import depth_time_ratio, photometric_misfit
from cemslam.geometry.lie import rotation_angle_deg, se3_exp, se3_inv
from cemslam.geometry.trajectory import read_tum
from cemslam.io.tum import TumSequence


def _frame(odo: RgbdOdometry, seq: TumSequence, colour: int, depth: int, stamped: bool) -> PreparedFrame:
    """Frame ``colour``'s colour with frame ``depth``'s depth (a depth image captured at another time)."""
    c, d = seq.frame(colour), seq.frame(depth)
    return odo.prepare(c.rgb, d.depth_m, c.intrinsics.as_array(), colour, c.timestamp_s,
                       d.timestamp_s if stamped else None)


def test_depth_time_ratio() -> None:
    g, z = np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.float32)
    K = np.array([1.0, 1.0, 2.0, 2.0])

    def frame(t_c: float, t_d: float | None) -> PreparedFrame:
        return PreparedFrame(g, z, K, 0, t_c, depth_timestamp_s=t_d)

    assert depth_time_ratio(frame(1.0, 1.01), frame(1.1, 1.16)) == pytest.approx(1.5)
    assert depth_time_ratio(frame(1.0, 1.02), frame(1.1, 1.12)) == pytest.approx(1.0)  # a constant offset
    assert depth_time_ratio(frame(1.0, None), frame(1.1, 1.16)) == 1.0
    assert depth_time_ratio(frame(1.0, 1.0), frame(1.1, 1.5)) == 2.0  # clipped
    assert depth_time_ratio(frame(1.0, 1.0), frame(1.0, 1.1)) == 1.0  # no colour interval


@pytest.mark.parametrize(("i", "j", "j_depth"), [(10, 12, 13), (30, 33, 35), (40, 43, 42)])
def test_depth_captured_later_is_compensated(sample_dir: Path, i: int, j: int, j_depth: int) -> None:
    """The current depth image is frame ``j_depth``'s while the colour is frame ``j``'s: told the depth capture time,
    the refinement compares the depth images under the motion between their captures and recovers the colour motion;
    without it the depth term pulls towards the depth images' motion."""
    seq = TumSequence(sample_dir)
    T_world_cam = read_tum(sample_dir / "groundtruth.txt").T_world_cam
    T_true = se3_inv(T_world_cam[i]) @ T_world_cam[j]
    odo = RgbdOdometry()
    errors = {}
    for stamped in (True, False):
        ref, cur = _frame(odo, seq, i, i, stamped), _frame(odo, seq, j, j_depth, stamped)
        res = odo.track(ref, cur)
        assert res.quality.ok, res.quality
        E = se3_inv(T_true) @ res.T_ref_cur
        errors[stamped] = (float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3]))
    moved = float(np.linalg.norm(T_true[:3, 3]))
    assert errors[True][0] < 0.1 * moved, (errors, moved)
    assert errors[True][0] < 0.2 * errors[False][0], errors


def test_photometric_misfit_is_least_at_the_true_motion(sample_dir: Path) -> None:
    """The median grey-level residual under the true motion is below that under motions 5 mm or 0.5 deg off, and
    inf when the points leave the image."""
    seq = TumSequence(sample_dir)
    T_world_cam = read_tum(sample_dir / "groundtruth.txt").T_world_cam
    odo = RgbdOdometry()
    ref, cur = _frame(odo, seq, 5, 5, False), _frame(odo, seq, 7, 7, False)
    us, vs, P, _ = reference_points(odo.config, ref)
    T_cur_ref = se3_inv(T_world_cam[7]) @ T_world_cam[5]
    at_truth = photometric_misfit(ref, cur, P, us, vs, T_cur_ref, 4)
    for off in ([0.005, 0, 0, 0, 0, 0], [0, 0, 0.005, 0, 0, 0], [0, 0, 0, 0, np.radians(0.5), 0]):
        assert at_truth < photometric_misfit(ref, cur, P, us, vs, se3_exp(np.array(off)) @ T_cur_ref, 4), off
    away = se3_exp(np.array([5.0, 0, 0, 0, 0, 0])) @ T_cur_ref  # 5 m to the side: nothing lands inside
    assert photometric_misfit(ref, cur, P, us, vs, away, 4) == float("inf")
