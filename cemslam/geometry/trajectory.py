"""Timestamped camera trajectories and TUM- and KITTI-format trajectory files.

A TUM trajectory file has one pose per line, ``timestamp tx ty tz qx qy qz qw`` (seconds, metres,
unit quaternion ``quat_xyzw``), describing ``T_world_cam`` (camera-to-world). Lines starting with ``#``
and blank lines are ignored; fields may be separated by spaces, tabs or commas.

A KITTI odometry pose file has one pose per line, the 12 values of the row-major (3, 4) block
``[R | t]`` of ``T_world_cam`` (metres), and no timestamps: pose ``k`` is frame ``k``. The same comment,
blank-line and separator rules apply.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from cemslam.errors import TrajectoryError
from cemslam.geometry.lie import R_to_quat_xyzw, quat_xyzw_to_R, so3_exp, so3_log
from cemslam.rows import Rows

logger = logging.getLogger(__name__)

_SEPARATORS = re.compile(r"[,\s]+")

TrajectoryFormat = Literal["tum", "kitti"]
_FIELDS = {8: "tum", 12: "kitti"}
_ROTATION_TOL = 1e-4
"""Largest accepted ``|R^T R - I|`` (element-wise) of a KITTI rotation block: files written with 6 significant
digits are orthonormal to ~1e-6."""


@dataclass
class Trajectory:
    """A sequence of timestamped camera poses.

    Attributes:
        timestamps_s: (N,) float64 timestamps, seconds.
        T_world_cam: (N, 4, 4) float64 camera-to-world transforms (translation in metres).
    """

    timestamps_s: np.ndarray
    T_world_cam: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps_s = np.asarray(self.timestamps_s, dtype=np.float64)
        self.T_world_cam = np.asarray(self.T_world_cam, dtype=np.float64)
        if self.timestamps_s.ndim != 1:
            raise ValueError(f"timestamps_s must be (N,), got shape {self.timestamps_s.shape}")
        n = self.timestamps_s.shape[0]
        if self.T_world_cam.shape != (n, 4, 4):
            raise ValueError(
                f"T_world_cam must be (N, 4, 4) with N = {n} (len(timestamps_s)), got shape {self.T_world_cam.shape}"
            )

    def __len__(self) -> int:
        return int(self.timestamps_s.shape[0])

    @property
    def positions_xyz(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame, metres."""
        return self.T_world_cam[:, :3, 3].copy()

    def subset(self, indices: np.ndarray) -> Trajectory:
        """A new trajectory holding the poses at ``indices`` ((K,) ints), in that order."""
        idx = np.asarray(indices, dtype=np.int64)
        return Trajectory(self.timestamps_s[idx].copy(), self.T_world_cam[idx].copy())

    def sorted_by_time(self) -> Trajectory:
        """A new trajectory sorted by timestamp (stable)."""
        return self.subset(np.argsort(self.timestamps_s, kind="stable"))

    def interpolate(self, times_s: np.ndarray) -> np.ndarray:
        """Poses at ``times_s`` ((M,) seconds) from the two poses around each time.

        Translation is interpolated linearly and rotation along the geodesic (slerp) between the neighbouring
        poses; a time equal to a pose's timestamp gives that pose exactly, and times before the first or after
        the last pose get the first or last pose (no extrapolation). The timestamps must be increasing.

        Returns:
            (M, 4, 4) float64 ``T_world_cam``.

        Raises:
            ValueError: ``times_s`` is not 1-D or not finite, the trajectory is empty or not sorted by time.
        """
        times = np.asarray(times_s, dtype=np.float64)
        if times.ndim != 1 or not np.all(np.isfinite(times)):
            raise ValueError(f"times_s must be (M,) finite seconds, got shape {times.shape}")
        ts = self.timestamps_s
        if len(ts) == 0:
            raise ValueError("cannot interpolate an empty trajectory")
        if np.any(np.diff(ts) <= 0):
            raise ValueError("interpolate needs strictly increasing timestamps (see sorted_by_time)")
        out = np.empty((times.size, 4, 4))
        hi = np.clip(np.searchsorted(ts, times, side="left"), 1, max(len(ts) - 1, 1))
        for k, (t, j) in enumerate(zip(times, hi, strict=True)):
            if len(ts) == 1 or t <= ts[0] or t >= ts[-1]:
                out[k] = self.T_world_cam[0 if len(ts) == 1 or t <= ts[0] else -1]
                continue
            T0, T1 = self.T_world_cam[j - 1], self.T_world_cam[j]
            a = (t - ts[j - 1]) / (ts[j] - ts[j - 1])
            if a == 1.0:
                out[k] = T1
                continue
            out[k] = np.eye(4)
            out[k, :3, :3] = T0[:3, :3] @ so3_exp(a * so3_log(T0[:3, :3].T @ T1[:3, :3]))
            out[k, :3, 3] = (1.0 - a) * T0[:3, 3] + a * T1[:3, 3]
        return out


class PoseBuffer:
    """A growing list of (4, 4) float64 poses in chunks of one array each (128 bytes per pose instead of a NumPy
    object each): ``append``, indexing (ints, negative ints and slices), assignment and ``len``.

    ``np.stack(buffer[:k])`` and ``buffer.array()`` give a (k, 4, 4) array. An int index gives a view of the stored
    pose while its chunk is in memory. With ``spill`` the chunks older than the newest two wait in an unnamed
    temporary file (`cemslam.rows.Rows`): a long run's memory does not grow with its poses, and the old ones are
    read back when indexed.
    """

    def __init__(self, capacity: int = 1024, spill: bool = False) -> None:
        """``capacity``: poses per chunk."""
        self._rows = Rows((4, 4), np.float64, chunk_rows=max(1, capacity), spill=spill, keep_chunks=1)

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, T: np.ndarray) -> None:
        """Add one (4, 4) pose."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"a pose must be (4, 4), got {T.shape}")
        self._rows.extend(T[None])

    def array(self) -> np.ndarray:
        """(N, 4, 4) array of every pose (a view when they lie in one chunk, else a copy)."""
        return self._rows.get(0, len(self._rows))

    def _index(self, key: int) -> int:
        i, n = int(key), len(self._rows)
        if not -n <= i < n:
            raise IndexError(f"pose {key} out of range [0, {n})")
        return i % n

    def __getitem__(self, key: int | slice) -> np.ndarray:
        if isinstance(key, slice):
            start, stop, step = key.indices(len(self._rows))
            if step == 1:
                return self._rows.get(start, max(start, stop))
            return self.array()[key]
        i = self._index(key)
        return self._rows.get(i, i + 1)[0]

    def __setitem__(self, key: int, T: np.ndarray) -> None:
        self._rows.set(self._index(key), np.asarray(T, dtype=np.float64))

    def __iter__(self) -> Iterator[np.ndarray]:
        """(4, 4) poses in order."""
        return iter(self.array())


def _parse_pose(values: list[float]) -> tuple[float, np.ndarray]:
    t, tx, ty, tz, qx, qy, qz, qw = values
    q = np.array([qx, qy, qz, qw])
    big = float(np.max(np.abs(q)))
    if big > 1e100:
        q = q / big  # huge components (1e308) would overflow the norm and silently give the identity
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_R(q)
    T[:3, 3] = (tx, ty, tz)
    return t, T


def read_tum(path: str | os.PathLike[str]) -> Trajectory:
    """Read a TUM trajectory file (``timestamp tx ty tz qx qy qz qw`` per line).

    Args:
        path: file to read.

    Returns:
        The trajectory, sorted by timestamp; ``T_world_cam`` is (N, 4, 4) with metres, quaternions are
        normalised.

    Raises:
        TrajectoryError: the file is missing or unreadable, a line is malformed (the message names the
            file and the 1-based line number), or the file holds no pose.
    """
    p = Path(path)
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    for line_no, fields in _data_lines(p):
        if len(fields) != 8:
            raise TrajectoryError(f"{p}:{line_no}: expected 8 fields 'timestamp tx ty tz qx qy qz qw', got {len(fields)}")
        try:
            values = [float(f) for f in fields]
        except ValueError as e:
            raise TrajectoryError(f"{p}:{line_no}: non-numeric field ({e})") from e
        if not np.all(np.isfinite(values)):
            raise TrajectoryError(f"{p}:{line_no}: non-finite value")
        try:
            t, T = _parse_pose(values)
        except ValueError as e:
            raise TrajectoryError(f"{p}:{line_no}: invalid quaternion ({e})") from e
        stamps.append(t)
        poses.append(T)

    if not stamps:
        raise TrajectoryError(f"trajectory file {p} holds no pose")
    traj = Trajectory(np.asarray(stamps), np.stack(poses))
    if np.any(np.diff(traj.timestamps_s) < 0):
        logger.info("%s: timestamps not sorted, sorting %d poses", p, len(traj))
        traj = traj.sorted_by_time()
    logger.debug("read %d poses from %s", len(traj), p)
    return traj


def write_tum(path: str | os.PathLike[str], traj: Trajectory, header: str | None = None) -> None:
    """Write a trajectory as a TUM file.

    Timestamps are written with ``%.6f`` (microseconds), translations (metres) and quaternions with
    ``%.9f``; quaternions are ``quat_xyzw`` with ``w >= 0``. A value that rounds to zero is written unsigned, so the
    last bits of a computed zero (``-1e-17`` or ``1e-17``) do not change the file.

    Args:
        path: file to write (parent folders are created).
        traj: the trajectory; ``T_world_cam`` (N, 4, 4).
        header: optional comment text; each of its lines is written prefixed with ``# ``.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", encoding="utf-8") as f:  # line by line: no list of every line held at once
        if header:
            f.writelines(f"# {h}".rstrip() + "\n" for h in header.splitlines())
        for t, T in zip(traj.timestamps_s, traj.T_world_cam, strict=True):
            q = R_to_quat_xyzw(T[:3, :3])
            x, y, z = T[:3, 3]
            f.write(f"{t:.6f} " + " ".join(_f9(v) for v in (x, y, z, q[0], q[1], q[2], q[3])) + "\n")
        if not header and len(traj) == 0:
            f.write("\n")
    logger.debug("wrote %d poses to %s", len(traj), p)


def _f9(value: float) -> str:
    """``value`` with 9 decimals, without the sign of a value that rounds to zero."""
    s = f"{value:.9f}"
    return "0.000000000" if s == "-0.000000000" else s


def _data_lines(p: Path) -> Iterator[tuple[int, list[str]]]:
    """``(1-based line number, fields)`` of each non-blank, non-comment line of the text file ``p``.

    Raises:
        TrajectoryError: the file is missing or unreadable.
    """
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as e:
        raise TrajectoryError(f"trajectory file not found: {p}") from e
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryError(f"cannot read trajectory file {p}: {e}") from e
    for line_no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            yield line_no, [f for f in _SEPARATORS.split(line) if f]


def detect_format(path: str | os.PathLike[str]) -> TrajectoryFormat:
    """The format of a trajectory file from its first data line: 8 numbers = TUM, 12 numbers = KITTI.

    Raises:
        TrajectoryError: the file is missing, unreadable or empty, or its first data line is neither (the
            message names the file and the line).
    """
    p = Path(path)
    for line_no, fields in _data_lines(p):
        fmt = _FIELDS.get(len(fields))
        if fmt is None:
            raise TrajectoryError(f"{p}:{line_no}: {len(fields)} fields: neither a TUM (8: 'timestamp tx ty tz qx qy "
                                  "qz qw') nor a KITTI (12: row-major 3x4 [R|t]) trajectory; use --format")
        return fmt  # type: ignore[return-value]
    raise TrajectoryError(f"trajectory file {p} holds no pose")


def read_kitti(path: str | os.PathLike[str], fps: float | None = None) -> Trajectory:
    """Read a KITTI odometry pose file (12 values per line: row-major (3, 4) ``[R | t]`` of ``T_world_cam``).

    Each rotation block is projected onto the nearest rotation (SVD) after the check below, so the metrics
    work on exact rotations.

    Args:
        path: file to read.
        fps: frame rate, Hz: timestamps are ``k / fps`` seconds; None: timestamps are the frame numbers
            ``k`` (0, 1, 2, ...), which pair poses by index but are not seconds.

    Returns:
        The trajectory in file order; ``T_world_cam`` (N, 4, 4), metres.

    Raises:
        ValueError: ``fps`` is not positive.
        TrajectoryError: the file is missing or unreadable, a line does not hold 12 finite numbers or its
            rotation block is not a proper rotation (orthonormal within 1e-4, determinant +1); the message
            names the file and the 1-based line number; or the file holds no pose.
    """
    if fps is not None and not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    p = Path(path)
    poses: list[np.ndarray] = []
    for line_no, fields in _data_lines(p):
        if len(fields) != 12:
            raise TrajectoryError(f"{p}:{line_no}: expected 12 fields (row-major 3x4 [R|t]), got {len(fields)}")
        try:
            values = np.array([float(f) for f in fields])
        except ValueError as e:
            raise TrajectoryError(f"{p}:{line_no}: non-numeric field ({e})") from e
        if not np.all(np.isfinite(values)):
            raise TrajectoryError(f"{p}:{line_no}: non-finite value")
        T = np.eye(4)
        T[:3, :] = values.reshape(3, 4)
        R = T[:3, :3]
        if np.max(np.abs(R.T @ R - np.eye(3))) > _ROTATION_TOL or np.linalg.det(R) <= 0:
            raise TrajectoryError(f"{p}:{line_no}: the 3x3 block is not a rotation (orthonormal, determinant +1)")
        u, _, vt = np.linalg.svd(R)
        T[:3, :3] = u @ vt
        poses.append(T)
    if not poses:
        raise TrajectoryError(f"trajectory file {p} holds no pose")
    k = np.arange(len(poses), dtype=np.float64)
    logger.debug("read %d KITTI poses from %s", len(poses), p)
    return Trajectory(k / fps if fps is not None else k, np.stack(poses))


def write_kitti(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write a trajectory as a KITTI pose file (timestamps are dropped; values with ``%.9e``).

    Args:
        path: file to write (parent folders are created).
        traj: the trajectory; ``T_world_cam`` (N, 4, 4), metres.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    lines = [" ".join(f"{v:.9e}" for v in T[:3, :].reshape(-1)) for T in traj.T_world_cam]
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    logger.debug("wrote %d KITTI poses to %s", len(traj), p)


def read_trajectory(path: str | os.PathLike[str], fmt: TrajectoryFormat | Literal["auto"] = "auto",
                    fps: float | None = None) -> tuple[Trajectory, TrajectoryFormat]:
    """Read a TUM or KITTI trajectory file (`read_tum`, `read_kitti`).

    Args:
        path: file to read.
        fmt: ``"tum"``, ``"kitti"`` or ``"auto"`` (`detect_format`).
        fps: frame rate of a KITTI file, Hz (see `read_kitti`); ignored for TUM.

    Returns:
        ``(trajectory, format)``.

    Raises:
        ValueError: unknown ``fmt``.
        TrajectoryError: see `detect_format`, `read_tum`, `read_kitti`.
    """
    if fmt not in ("tum", "kitti", "auto"):
        raise ValueError(f"fmt must be 'tum', 'kitti' or 'auto', got {fmt!r}")
    found: TrajectoryFormat = detect_format(path) if fmt == "auto" else fmt
    return (read_tum(path) if found == "tum" else read_kitti(path, fps)), found
