"""Tests for cemslam.geometry.trajectory: TUM and KITTI file reading and writing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cemslam.errors import TrajectoryError
from cemslam.geometry.lie import se3_exp
from cemslam.geometry.trajectory import (
    Trajectory,
    detect_format,
    read_kitti,
    read_trajectory,
    read_tum,
    write_kitti,
    write_tum,
)


def _random_trajectory(n: int, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    stamps = 1.3e9 + np.arange(n) / 30.0
    poses = np.stack([se3_exp(rng.normal(scale=[1.0, 1.0, 1.0, 1.5, 1.5, 1.5])) for _ in range(n)])
    return Trajectory(stamps, poses)


def test_round_trip(tmp_path: Path) -> None:
    traj = _random_trajectory(50)
    path = tmp_path / "sub" / "traj.txt"
    write_tum(path, traj, header="estimated\ncemslam test")
    text = path.read_text().splitlines()
    assert text[0] == "# estimated" and text[1] == "# cemslam test"
    back = read_tum(path)
    assert len(back) == len(traj)
    np.testing.assert_allclose(back.timestamps_s, traj.timestamps_s, atol=1e-6, rtol=0)
    np.testing.assert_allclose(back.T_world_cam, traj.T_world_cam, atol=1e-8, rtol=0)
    # Quaternions are written with w >= 0.
    qw = np.array([float(line.split()[7]) for line in text[2:]])
    assert np.all(qw >= 0)


def test_comments_blank_lines_commas_and_sorting(tmp_path: Path) -> None:
    path = tmp_path / "gt.txt"
    path.write_text(
        "# ground truth\n"
        "# timestamp tx ty tz qx qy qz qw\n"
        "\n"
        "2.0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0\n"
        "   # indented comment\n"
        "1.0 0.5 0.0 0.0 0 0 0.7071068 0.7071068\n"
        "3.0\t0 0 0 0 0 0 2\n"  # unnormalised quaternion
    )
    traj = read_tum(path)
    assert len(traj) == 3
    np.testing.assert_allclose(traj.timestamps_s, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(traj.positions_xyz[1], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(traj.T_world_cam[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(traj.T_world_cam[2], np.eye(4))


@pytest.mark.parametrize(
    "bad_line",
    ["1.0 0 0 0 0 0 1", "1.0 0 0 0 0 0 0 1 5", "1.0 0 0 x 0 0 0 1", "1.0 0 0 0 0 0 0 0", "1.0 0 nan 0 0 0 0 1"],
)
def test_malformed_line_names_file_and_line(tmp_path: Path, bad_line: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text("# header\n0.0 0 0 0 0 0 0 1\n\n" + bad_line + "\n")
    with pytest.raises(TrajectoryError, match=r"bad\.txt:4") as info:
        read_tum(path)
    assert str(path) in str(info.value)


def test_missing_and_empty_files(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match="not found"):
        read_tum(tmp_path / "nope.txt")
    empty = tmp_path / "empty.txt"
    empty.write_text("# only a comment\n\n")
    with pytest.raises(TrajectoryError, match="no pose"):
        read_tum(empty)


def test_trajectory_validation() -> None:
    with pytest.raises(ValueError, match="T_world_cam"):
        Trajectory(np.zeros(3), np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="timestamps_s"):
        Trajectory(np.zeros((3, 1)), np.zeros((3, 4, 4)))
    traj = Trajectory(np.arange(2.0), np.stack([np.eye(4)] * 2))
    assert len(traj) == 2
    assert traj.positions_xyz.shape == (2, 3)
    assert traj.T_world_cam.dtype == np.float64


def test_pose_buffer_grows_indexes_and_stacks() -> None:
    from cemslam.geometry.trajectory import PoseBuffer

    rng = np.random.default_rng(0)
    poses = [np.eye(4) + 0.01 * i * rng.normal(size=(4, 4)) for i in range(7)]
    buf = PoseBuffer(capacity=2)  # forces two reallocations
    for T in poses:
        buf.append(T)
    assert len(buf) == 7
    np.testing.assert_array_equal(buf[-1], poses[-1])
    np.testing.assert_array_equal(buf[3], poses[3])
    np.testing.assert_array_equal(np.stack(buf[:4]), np.stack(poses[:4]))
    np.testing.assert_array_equal(buf.array(), np.stack(poses))
    buf[2] = np.eye(4)
    np.testing.assert_array_equal(buf[2], np.eye(4))
    assert len(list(buf)) == 7
    with pytest.raises(IndexError):
        buf[7]
    with pytest.raises(ValueError):
        buf.append(np.eye(3))


def _pose(yaw_deg: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t
    return T


def test_interpolate_slerp_and_linear_translation() -> None:
    traj = Trajectory(np.array([1.0, 2.0, 4.0]),
                      np.stack([_pose(0, (0, 0, 0)), _pose(90, (1, 2, 0)), _pose(30, (3, 2, 2))]))
    got = traj.interpolate(np.array([1.25, 2.0, 3.0, 4.0]))
    np.testing.assert_allclose(got[0], _pose(22.5, (0.25, 0.5, 0)), atol=1e-12)
    np.testing.assert_array_equal(got[1], traj.T_world_cam[1])  # at a pose's own time: that pose exactly
    np.testing.assert_allclose(got[2], _pose(60, (2, 2, 1)), atol=1e-12)
    np.testing.assert_array_equal(got[3], traj.T_world_cam[2])


def test_interpolate_clamps_and_checks() -> None:
    traj = Trajectory(np.array([1.0, 2.0]), np.stack([_pose(0, (0, 0, 0)), _pose(10, (1, 0, 0))]))
    got = traj.interpolate(np.array([0.0, 5.0]))
    np.testing.assert_array_equal(got[0], traj.T_world_cam[0])
    np.testing.assert_array_equal(got[1], traj.T_world_cam[1])
    single = Trajectory(np.array([1.0]), _pose(5, (1, 1, 1))[None])
    np.testing.assert_array_equal(single.interpolate(np.array([0.5, 3.0])), np.stack([single.T_world_cam[0]] * 2))
    with pytest.raises(ValueError, match="increasing"):
        Trajectory(np.array([2.0, 1.0]), traj.T_world_cam).interpolate(np.array([1.5]))
    with pytest.raises(ValueError, match="finite"):
        traj.interpolate(np.array([np.nan]))


# --------------------------------------------------------------------------------------------------
# KITTI pose files
# --------------------------------------------------------------------------------------------------

_KITTI_IDENTITY = "1 0 0 0 0 1 0 0 0 0 1 0"


def test_kitti_round_trip_and_timestamps(tmp_path: Path) -> None:
    traj = _random_trajectory(40, seed=4)
    path = tmp_path / "sub" / "poses.txt"
    write_kitti(path, traj)
    lines = path.read_text().splitlines()
    assert len(lines) == 40 and all(len(line.split()) == 12 for line in lines)
    back = read_kitti(path)
    np.testing.assert_allclose(back.T_world_cam, traj.T_world_cam, atol=1e-8, rtol=0)
    np.testing.assert_array_equal(back.timestamps_s, np.arange(40.0))  # frame numbers without fps
    np.testing.assert_allclose(read_kitti(path, fps=10.0).timestamps_s, np.arange(40) / 10.0)
    assert detect_format(path) == "kitti"
    t, fmt = read_trajectory(path, fps=10.0)
    assert fmt == "kitti" and t.timestamps_s[1] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="fps"):
        read_kitti(path, fps=0.0)


def test_kitti_six_digit_file_is_accepted_and_made_exactly_rigid(tmp_path: Path) -> None:
    # KITTI's own files print 6 significant digits: rotations orthonormal to ~1e-6 only.
    traj = _random_trajectory(5, seed=2)
    path = tmp_path / "poses.txt"
    path.write_text("# comment\n\n" + "\n".join(",".join(f"{v:.6e}" for v in T[:3].ravel()) for T in traj.T_world_cam))
    back = read_kitti(path)
    R = back.T_world_cam[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nki,nkj->nij", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(back.T_world_cam, traj.T_world_cam, atol=1e-5)


@pytest.mark.parametrize(
    ("bad_line", "match"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1", "expected 12 fields"),
        ("1 0 0 0 0 1 0 0 0 0 1 x", "non-numeric"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0", "non-finite"),
        ("1 0 0 inf 0 1 0 0 0 0 1 0", "non-finite"),
        ("2 0 0 0 0 1 0 0 0 0 1 0", "not a rotation"),  # scaled
        ("1 0 0 0 0 1 0 0 0 0 -1 0", "not a rotation"),  # reflection
        ("1 0.01 0 0 0 1 0 0 0 0 1 0", "not a rotation"),  # sheared
    ],
)
def test_kitti_bad_line_names_file_and_line(tmp_path: Path, bad_line: str, match: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(f"{_KITTI_IDENTITY}\n# comment\n{bad_line}\n")
    with pytest.raises(TrajectoryError, match=match) as exc:
        read_kitti(path)
    assert f"{path}:3:" in str(exc.value)


def test_kitti_missing_and_empty(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match="not found"):
        read_kitti(tmp_path / "nope.txt")
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(TrajectoryError, match="no pose"):
        read_kitti(empty)
    with pytest.raises(TrajectoryError, match="no pose"):
        detect_format(empty)


def test_detect_format(tmp_path: Path) -> None:
    tum = tmp_path / "tum.txt"
    write_tum(tum, _random_trajectory(3), header="header line")
    assert detect_format(tum) == "tum"
    t, fmt = read_trajectory(tum)
    assert fmt == "tum" and len(t) == 3
    odd = tmp_path / "odd.txt"
    odd.write_text("# x\n1 2 3 4 5 6 7\n")
    with pytest.raises(TrajectoryError, match=r"odd\.txt:2: 7 fields: neither a TUM \(8") as exc:
        detect_format(odd)
    assert "\n" not in str(exc.value)
    # An explicit format reads the file as told (and reports that format's error).
    with pytest.raises(TrajectoryError, match="expected 12 fields"):
        read_trajectory(tum, "kitti")
    with pytest.raises(ValueError, match="fmt"):
        read_trajectory(tum, "euroc")  # type: ignore[arg-type]


def test_pose_buffer_spills_old_chunks_and_reads_them_back() -> None:
    from cemslam.geometry.trajectory import PoseBuffer

    rng = np.random.default_rng(1)
    poses = [np.eye(4) + 0.01 * rng.normal(size=(4, 4)) for _ in range(11)]
    buf = PoseBuffer(capacity=2, spill=True)  # chunks of 2 poses: all but the newest two go to the file
    for T in poses:
        buf.append(T)
    assert buf._rows.in_memory == 2
    for k in (0, 3, -1, 6):
        np.testing.assert_array_equal(buf[k], poses[k])
    buf[1] = np.eye(4)  # a spilled pose
    poses[1] = np.eye(4)
    np.testing.assert_array_equal(buf.array(), np.stack(poses))
    np.testing.assert_array_equal(np.stack(buf[:5]), np.stack(poses[:5]))
    np.testing.assert_array_equal(buf[1:9:3], np.stack(poses[1:9:3]))
    assert [float(T[0, 0]) for T in buf] == [float(T[0, 0]) for T in poses]


def test_write_tum_writes_a_computed_zero_unsigned(tmp_path: Path) -> None:
    """Two runs whose poses differ only in the last bits of a zero (-1e-17 against 1e-17) write the same file."""
    files = []
    for k, tiny in enumerate((-1e-17, 1e-17)):
        T = np.eye(4)
        T[:3, 3] = [tiny, 0.5, -2e-10]
        write_tum(tmp_path / f"{k}.tum", Trajectory(np.array([1.0]), T[None]))
        files.append((tmp_path / f"{k}.tum").read_text())
    assert files[0] == files[1]
    assert files[0].split()[1:4] == ["0.000000000", "0.500000000", "0.000000000"]
    np.testing.assert_allclose(read_tum(tmp_path / "0.tum").T_world_cam[0, :3, 3], [0.0, 0.5, 0.0])
