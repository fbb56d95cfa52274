"""Trajectory metrics: absolute trajectory error (ATE) and relative pose error (RPE), numpy only.

Definitions follow the TUM RGB-D benchmark (Sturm et al., IROS 2012) as implemented by evo
(``metrics.APE`` / ``metrics.RPE`` with ``PoseRelation.translation_part`` and ``rotation_angle_deg``);
evo itself is GPL and is used only as a test oracle, never imported here.

* Association: `cemslam.io.association.associate` (TUM ``associate.py`` semantics) of the estimate's
  timestamps to the ground truth's, ``max_diff_s`` seconds.
* ATE: estimate positions aligned onto ground truth with Umeyama (``se3``: rotation + translation,
  ``sim3``: + scale, ``none``), error = ``|| s R p_est + t - p_gt ||`` in metres.
* RPE: for index pairs ``(i, j)`` of the associated poses, ``E = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j)``;
  translation error = ``||trans(E)||`` (m), rotation error = angle of ``rot(E)`` (deg).
  Pair selection:

  - ``delta_unit="f"`` (frames): evo's ``filter_pairs_by_index`` with ``all_pairs=False``, i.e.
    consecutive non-overlapping pairs ``(0, d), (d, 2d), ...``; for ``delta=1`` every consecutive pair.
  - ``delta_unit="s"`` (seconds): evo (1.38) does not implement a time delta for RPE (its
    ``id_pairs_from_delta`` raises "unsupported delta unit" for ``Unit.seconds``), so this follows the
    TUM benchmark's ``evaluate_rpe.py --fixed_delta --delta_unit s``, the usual "per second" RPE: for
    every associated pose ``i``, ``j`` = the associated pose whose (estimate) timestamp is nearest to
    ``t_i + delta``; the pair is dropped when ``j`` is the last pose (TUM's end-of-sequence rule) or
    ``j <= i``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from cemslam.errors import TrajectoryError
from cemslam.geometry.trajectory import Trajectory
from cemslam.io.association import associate

logger = logging.getLogger(__name__)

AlignMode = Literal["se3", "sim3", "none"]
DeltaUnit = Literal["f", "s"]

_ALIGN_MODES = ("se3", "sim3", "none")
_DELTA_UNITS = ("f", "s")


# --------------------------------------------------------------------------------------------------
# Alignment
# --------------------------------------------------------------------------------------------------


def align_umeyama(src_xyz: np.ndarray, dst_xyz: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (or rigid) transform mapping ``src`` points onto ``dst`` (Umeyama 1991).

    Minimises ``sum_k || s R src_k + t - dst_k ||^2`` over rotations ``R``, translations ``t`` and, when
    ``with_scale``, scales ``s`` (else ``s = 1``). Same result as evo's ``geometry.umeyama_alignment``.

    Args:
        src_xyz: (N, 3) source points, metres.
        dst_xyz: (N, 3) destination points, metres.
        with_scale: also estimate the scale ``s``.

    Returns:
        ``(R, t, s)``: (3, 3) rotation, (3,) translation in metres, scale (float); ``s*R@src + t ~ dst``.

    Raises:
        ValueError: shapes differ or are not (N, 3), fewer than 2 points, or the points are degenerate
            (covariance rank below 2, e.g. all points identical or collinear), where the alignment is
            not unique.
    """
    src = np.asarray(src_xyz, dtype=np.float64)
    dst = np.asarray(dst_xyz, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src_xyz must be (N, 3), got shape {src.shape}")
    if dst.shape != src.shape:
        raise ValueError(f"dst_xyz must have the shape of src_xyz {src.shape}, got {dst.shape}")
    n = src.shape[0]
    if n < 2:
        raise ValueError(f"Umeyama alignment needs at least 2 points, got {n}")

    mean_src = src.mean(axis=0)
    mean_dst = dst.mean(axis=0)
    src_c = src - mean_src
    dst_c = dst - mean_dst
    var_src = float(np.sum(src_c**2)) / n  # eq. 36
    cov = dst_c.T @ src_c / n  # eq. 38, (3, 3)

    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise ValueError("degenerate point sets (covariance rank < 2): Umeyama alignment is not unique")
    S = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        S[2, 2] = -1.0  # reflection -> proper rotation
    R = u @ S @ vt  # eq. 40
    s = float(np.trace(np.diag(d) @ S) / var_src) if with_scale else 1.0  # eq. 42
    t = mean_dst - s * R @ mean_src  # eq. 41
    return R, t, s


# --------------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------------


@dataclass
class Stats:
    """Summary statistics of a set of errors (same definitions as evo: ``std`` is the population std).

    Attributes:
        rmse: root mean square.
        mean: arithmetic mean.
        median: median.
        std: standard deviation (``ddof=0``).
        min: smallest error.
        max: largest error.
        n: number of errors.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    @classmethod
    def from_errors(cls, errors: np.ndarray) -> Stats:
        """Statistics of ``errors`` ((K,) array, any unit, K >= 1).

        Raises:
            ValueError: ``errors`` is empty or not one-dimensional.
        """
        e = np.asarray(errors, dtype=np.float64)
        if e.ndim != 1:
            raise ValueError(f"errors must be (K,), got shape {e.shape}")
        if e.size == 0:
            raise ValueError("cannot compute statistics of an empty error array")
        return cls(
            rmse=math.sqrt(float(np.mean(e**2))),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            n=int(e.size),
        )

    def to_dict(self) -> dict[str, float | int]:
        """Plain-Python dict (JSON-serialisable)."""
        return asdict(self)


# --------------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------------


@dataclass
class AteResult:
    """Absolute trajectory error.

    Attributes:
        stats: statistics of the position errors, metres.
        align: alignment mode used (``"se3"``, ``"sim3"`` or ``"none"``).
        scale: scale ``s`` of the alignment (1.0 unless ``"sim3"``).
        T_gt_est_alignment: (4, 4) alignment ``[[s R, t], [0, 1]]`` mapping estimate positions into the
            ground-truth frame (a similarity when ``"sim3"``).
        est_indices: (K,) indices into the estimate of the associated poses.
        gt_indices: (K,) indices into the ground truth of the associated poses.
        errors_m: (K,) per-pose position errors, metres.
    """

    stats: Stats
    align: str
    scale: float
    T_gt_est_alignment: np.ndarray
    est_indices: np.ndarray
    gt_indices: np.ndarray
    errors_m: np.ndarray


@dataclass
class RpeResult:
    """Relative pose error.

    Attributes:
        trans: statistics of the translation errors, metres.
        rot_deg: statistics of the rotation errors, degrees.
        delta: pair distance, in ``delta_unit``.
        delta_unit: ``"f"`` (frames) or ``"s"`` (seconds).
        n_pairs: number of pose pairs.
        pairs: (n_pairs, 2) indices ``(i, j)`` into the associated poses.
        trans_errors_m: (n_pairs,) translation errors, metres.
        rot_errors_deg: (n_pairs,) rotation errors, degrees.
    """

    trans: Stats
    rot_deg: Stats
    delta: float
    delta_unit: str
    n_pairs: int
    pairs: np.ndarray
    trans_errors_m: np.ndarray
    rot_errors_deg: np.ndarray


# --------------------------------------------------------------------------------------------------
# ATE / RPE
# --------------------------------------------------------------------------------------------------


def _associate(
    est: Trajectory, gt: Trajectory, max_diff_s: float, min_matches: int, what: str
) -> tuple[np.ndarray, np.ndarray]:
    idx_est, idx_gt = associate(est.timestamps_s, gt.timestamps_s, max_diff_s)
    if idx_est.size < min_matches:
        raise TrajectoryError(
            f"{what}: only {idx_est.size} of {len(est)} estimated poses associate with the {len(gt)} "
            f"ground-truth poses within {max_diff_s} s (need at least {min_matches}); "
            "check that both trajectories use the same clock"
        )
    return idx_est, idx_gt


def ate(est: Trajectory, gt: Trajectory, align: AlignMode = "se3", max_diff_s: float = 0.02) -> AteResult:
    """Absolute trajectory error of ``est`` against ``gt``.

    Args:
        est: estimated trajectory.
        gt: ground-truth trajectory.
        align: ``"se3"`` (rigid Umeyama), ``"sim3"`` (Umeyama with scale) or ``"none"``.
        max_diff_s: association tolerance, seconds.

    Returns:
        The `AteResult` (errors in metres).

    Raises:
        ValueError: unknown ``align``.
        TrajectoryError: fewer than 3 poses associate (2 with ``align="none"``), or the associated
            positions are degenerate for the alignment.
    """
    if align not in _ALIGN_MODES:
        raise ValueError(f"align must be one of {_ALIGN_MODES}, got {align!r}")
    idx_est, idx_gt = _associate(est, gt, max_diff_s, 2 if align == "none" else 3, "ATE")
    p_est = est.T_world_cam[idx_est, :3, 3]
    p_gt = gt.T_world_cam[idx_gt, :3, 3]
    if align == "none":
        R, t, s = np.eye(3), np.zeros(3), 1.0
    else:
        try:
            R, t, s = align_umeyama(p_est, p_gt, with_scale=align == "sim3")
        except ValueError as e:
            raise TrajectoryError(f"ATE: cannot align the estimate ({e})") from e
    errors = np.linalg.norm(s * p_est @ R.T + t - p_gt, axis=1)
    T_align = np.eye(4)
    T_align[:3, :3] = s * R
    T_align[:3, 3] = t
    stats = Stats.from_errors(errors)
    logger.debug("ATE (%s) over %d poses: rmse %.6f m, scale %.6f", align, stats.n, stats.rmse, s)
    return AteResult(
        stats=stats,
        align=align,
        scale=float(s),
        T_gt_est_alignment=T_align,
        est_indices=idx_est,
        gt_indices=idx_gt,
        errors_m=errors,
    )


def _nearest_index(sorted_values: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Index of the nearest value in ``sorted_values`` (K,) for each target (M,); ties -> lower index."""
    k = np.searchsorted(sorted_values, targets, side="left")
    hi = np.clip(k, 0, sorted_values.size - 1)
    lo = np.clip(k - 1, 0, sorted_values.size - 1)
    choose_lo = np.abs(targets - sorted_values[lo]) <= np.abs(sorted_values[hi] - targets)
    return np.where(choose_lo, lo, hi)


def rpe_pairs(timestamps_s: np.ndarray, delta: float, delta_unit: DeltaUnit) -> np.ndarray:
    """Pose pairs ``(i, j)`` used by `rpe`, see the module docstring.

    Args:
        timestamps_s: (K,) sorted timestamps of the associated poses, seconds.
        delta: pair distance: a positive integer for ``"f"``, positive seconds for ``"s"``.
        delta_unit: ``"f"`` (frames) or ``"s"`` (seconds).

    Returns:
        (P, 2) int64 array of index pairs with ``i < j`` (P may be 0).

    Raises:
        ValueError: unknown unit, non-positive delta, or a non-integer frame delta.
    """
    ts = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    k = ts.size
    if delta_unit not in _DELTA_UNITS:
        raise ValueError(f"delta_unit must be one of {_DELTA_UNITS}, got {delta_unit!r}")
    if not delta > 0:
        raise ValueError(f"delta must be positive, got {delta}")
    if delta_unit == "f":
        if float(delta) != int(delta):
            raise ValueError(f"delta must be an integer number of frames, got {delta}")
        ids = np.arange(0, k, int(delta), dtype=np.int64)
        return np.stack([ids[:-1], ids[1:]], axis=1) if ids.size > 1 else np.zeros((0, 2), np.int64)
    if k < 2:
        return np.zeros((0, 2), dtype=np.int64)
    i = np.arange(k, dtype=np.int64)
    j = _nearest_index(ts, ts + float(delta))
    keep = (j != k - 1) & (j > i)
    return np.stack([i[keep], j[keep]], axis=1)


_RPE_BLOCK = 1024
"""Pose pairs per block of `rpe`."""


def rpe(
    est: Trajectory,
    gt: Trajectory,
    delta: float = 1,
    delta_unit: DeltaUnit = "f",
    max_diff_s: float = 0.02,
) -> RpeResult:
    """Relative pose error of ``est`` against ``gt`` (no alignment: RPE is invariant to a rigid one).

    Args:
        est: estimated trajectory.
        gt: ground-truth trajectory.
        delta: pair distance, frames (integer) for ``"f"``, seconds for ``"s"``.
        delta_unit: ``"f"`` or ``"s"``; see the module docstring for the pair selection.
        max_diff_s: association tolerance, seconds.

    Returns:
        The `RpeResult` (translation in metres, rotation in degrees).

    Raises:
        ValueError: bad ``delta`` or ``delta_unit``.
        TrajectoryError: fewer than 2 poses associate, or ``delta`` yields no pose pair.
    """
    if delta_unit not in _DELTA_UNITS:
        raise ValueError(f"delta_unit must be one of {_DELTA_UNITS}, got {delta_unit!r}")
    idx_est, idx_gt = _associate(est, gt, max_diff_s, 2, "RPE")
    pairs = rpe_pairs(est.timestamps_s[idx_est], delta, delta_unit)
    if pairs.shape[0] == 0:
        raise TrajectoryError(
            f"RPE: delta = {delta} ({delta_unit}) yields no pose pair among the {idx_est.size} "
            "associated poses; use a smaller delta"
        )
    # E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j), vectorised on the rotation and translation blocks without forming
    # (P, 4, 4) stacks (a 10,000-frame run used to peak ~13 MB here): with relative motions (R_p, t_p), (R_q, t_q),
    # E's translation is R_q^T (t_p - t_q), whose norm is |t_p - t_q|, and trace(R_q^T R_p) = sum(R_q * R_p).
    # Pairs go in blocks, so the temporaries stay a few hundred KB whatever the length (each pair's errors are
    # computed alone, so the blocks do not change them).
    trans_err, rot_err = np.empty(len(pairs)), np.empty(len(pairs))
    for s in range(0, len(pairs), _RPE_BLOCK):
        block = pairs[s : s + _RPE_BLOCK]
        i = idx_est[block[:, 0]], idx_gt[block[:, 0]]
        j = idx_est[block[:, 1]], idx_gt[block[:, 1]]
        rel = []
        for T, a, b in ((est.T_world_cam, i[0], j[0]), (gt.T_world_cam, i[1], j[1])):
            R_a = T[a, :3, :3]
            rel.append((np.einsum("nki,nkj->nij", R_a, T[b, :3, :3]),
                        np.einsum("nki,nk->ni", R_a, T[b, :3, 3] - T[a, :3, 3])))
        (R_p, t_p), (R_q, t_q) = rel
        trans_err[s : s + len(block)] = np.linalg.norm(t_p - t_q, axis=1)
        cos = np.clip((np.einsum("nij,nij->n", R_q, R_p) - 1.0) / 2.0, -1.0, 1.0)
        rot_err[s : s + len(block)] = np.degrees(np.arccos(cos))
    result = RpeResult(
        trans=Stats.from_errors(trans_err),
        rot_deg=Stats.from_errors(rot_err),
        delta=float(delta) if delta_unit == "s" else int(delta),
        delta_unit=delta_unit,
        n_pairs=int(pairs.shape[0]),
        pairs=pairs,
        trans_errors_m=trans_err,
        rot_errors_deg=rot_err,
    )
    logger.debug(
        "RPE (delta %s %s) over %d pairs: trans rmse %.6f m, rot rmse %.6f deg",
        delta,
        delta_unit,
        result.n_pairs,
        result.trans.rmse,
        result.rot_deg.rmse,
    )
    return result


# --------------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------------


def _rpe_dict(r: RpeResult) -> dict[str, Any]:
    return {
        "delta": r.delta,
        "delta_unit": r.delta_unit,
        "n_pairs": r.n_pairs,
        "trans_m": r.trans.to_dict(),
        "rot_deg": r.rot_deg.to_dict(),
    }


def evaluate(
    est: Trajectory,
    gt: Trajectory,
    align: AlignMode = "se3",
    delta: float = 1,
    delta_unit: DeltaUnit = "f",
    max_diff_s: float = 0.02,
    per_second: bool = True,
) -> dict[str, Any]:
    """ATE and RPE of ``est`` against ``gt`` as a JSON-serialisable dict.

    Always reports RPE per frame (delta 1 f) and, when ``per_second``, per second (delta 1 s); when
    ``(delta, delta_unit)`` is another setting, that RPE is reported too under ``"rpe"``.

    Args:
        est: estimated trajectory.
        gt: ground-truth trajectory.
        align: ATE alignment, ``"se3"``, ``"sim3"`` or ``"none"``.
        delta: extra RPE pair distance (frames or seconds).
        delta_unit: ``"f"`` or ``"s"``.
        max_diff_s: association tolerance, seconds.
        per_second: also report RPE per second (False for timestamps that are not seconds, e.g. frame
            numbers of a KITTI file); ``rpe_per_second`` is then None.

    Returns:
        ``{"n_est", "n_gt", "n_matched", "max_diff_s", "ate": {"align", "scale", "unit": "m", "rmse",
        "mean", "median", "std", "min", "max", "n"}, "rpe_per_frame": {"delta", "delta_unit", "n_pairs",
        "trans_m": {...stats}, "rot_deg": {...stats}}, "rpe_per_second": {...} or None, ["rpe": {...}]}``.
        ``rpe_per_second`` is None (with a logged warning) when the associated poses span too short a
        time for a 1 s pair.

    Raises:
        TrajectoryError: too few poses associate (see `ate`, `rpe`).
    """
    a = ate(est, gt, align=align, max_diff_s=max_diff_s)
    out: dict[str, Any] = {
        "n_est": len(est),
        "n_gt": len(gt),
        "n_matched": int(a.est_indices.size),
        "max_diff_s": float(max_diff_s),
        "ate": {"align": a.align, "scale": a.scale, "unit": "m", **a.stats.to_dict()},
        "rpe_per_frame": _rpe_dict(rpe(est, gt, 1, "f", max_diff_s)),
    }
    out["rpe_per_second"] = None
    if per_second:
        try:
            out["rpe_per_second"] = _rpe_dict(rpe(est, gt, 1.0, "s", max_diff_s))
        except TrajectoryError as e:
            logger.warning("RPE per second not reported: %s", e)
    if (float(delta), delta_unit) not in ((1.0, "f"), (1.0, "s")):
        out["rpe"] = _rpe_dict(rpe(est, gt, delta, delta_unit, max_diff_s))
    return out


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def format_metrics_table(results: dict[str, dict[str, Any]]) -> str:
    """Markdown table comparing several `evaluate` results side by side.

    Args:
        results: ``{name: evaluate(...) dict}``, e.g. ``{"raw": ..., "optimized": ...}``; one column each.

    Returns:
        A markdown table: rows ATE RMSE/mean/median (m), RPE translation RMSE/mean/median (m) and RPE
        rotation RMSE/mean/median (deg), per frame and per second; missing entries read ``n/a``.
    """
    names = list(results)
    header = "| metric | " + " | ".join(names) + " |"
    rule = "|---|" + "---|" * len(names)
    lines = [header, rule]

    def row(label: str, getter: Any, digits: int) -> None:
        cells = []
        for name in names:
            try:
                value = getter(results[name])
            except (KeyError, TypeError):
                value = None
            cells.append(_fmt(value, digits))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    for stat in ("rmse", "mean", "median"):
        row(f"ATE {stat} (m)", lambda r, s=stat: r["ate"][s], 4)
    for key, label in (("rpe_per_frame", "per frame"), ("rpe_per_second", "per second")):
        for stat in ("rmse", "mean", "median"):
            row(f"RPE trans {stat} (m, {label})", lambda r, k=key, s=stat: r[k]["trans_m"][s], 4)
        for stat in ("rmse", "mean", "median"):
            row(f"RPE rot {stat} (deg, {label})", lambda r, k=key, s=stat: r[k]["rot_deg"][s], 3)
    return "\n".join(lines)
