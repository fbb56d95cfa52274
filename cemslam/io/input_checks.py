"""Checks on a TUM sequence before tracking: input that reads fine but is probably wrong.

Each check reads at most a few images (first, middle and last frame) and returns a `CheckResult`; a failed
check logs one warning saying what looks wrong and the setting that fixes it. Checks never change the data
or the run: the run report lists their results under ``input_checks``. The one fatal case is depth that no
depth scale makes plausible (`DepthUnitError`).

Checks: depth unit (``dataset.depth_scale``), timestamp unit, intrinsics against the image size, colour and
depth lists swapped, ground truth covering the images' time range, depth registered to the colour images and
of the same time (`check_registration`, which reads `REGISTRATION_FRAMES` frames).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cemslam.errors import CalibrationError, CemslamError, DatasetError, DepthUnitError
from cemslam.geometry.trajectory import Trajectory
from cemslam.io.registration import WORK_WIDTH, RegistrationOffset, frame_offset
from cemslam.io.tum import Intrinsics, TumSequence, read_list_file

log = logging.getLogger(__name__)

PLAUSIBLE_DEPTH_M = (0.2, 10.0)
"""Median valid depth, metres, that passes the depth-unit check."""
SUGGESTED_DEPTH_M = (0.3, 8.0)
"""Median depth, metres, a suggested ``dataset.depth_scale`` must give (the one closest to 2 m in log scale wins)."""
DEPTH_SCALES = (5000.0, 1000.0, 10000.0, 100.0, 1.0)
"""Depth PNG units per metre tried for a suggestion: TUM (0.2 mm), millimetres, 0.1 mm, centimetres, metres."""
PLAUSIBLE_RATE_HZ = (0.5, 1000.0)
"""Frame rate (1 / median frame interval) that passes the timestamp-unit check."""
TIME_UNITS = (("milliseconds", 1e-3), ("microseconds", 1e-6), ("nanoseconds", 1e-9))
"""Timestamp units tried when the frame rate is implausibly low, with their factor to seconds."""
PLAUSIBLE_HFOV_DEG = (30.0, 150.0)
"""Horizontal field of view 2 atan(W / 2 fx) that passes the intrinsics check, degrees."""
MAX_CENTRE_OFFSET = 0.2
"""Largest distance of the principal point from the image centre, as a fraction of the width (height)."""
SCALED_CENTRE_OFFSET = 0.1
"""Intrinsics scaled by 2 or 0.5 are suggested when their principal point is this close to the centre."""
REGISTRATION_FRAMES = 15
"""Frames (evenly spread over the sequence) whose colour/depth offset the registration check measures."""
MAX_REGISTRATION_OFFSET_PX = 6.0
"""A frame whose colour/depth offset (`cemslam.io.registration`, pixels at a width of about 320) is larger is
off."""
MAX_FRAMES_OFF = 2 / 3
"""The registration check warns when at least this fraction of its frames is off: between what good data and
misregistered, mirrored or desynchronised twins give (measured: docs/input.md)."""
MIN_REGISTRATION_FRAMES = 3
"""Fewer frames with enough depth contours than this: the registration check does not judge."""


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one input check."""

    check: str
    """Name of the check, e.g. ``"depth_unit"``."""
    ok: bool
    message: str
    """What was found; when not ok, what looks wrong and the setting that fixes it."""
    details: dict[str, Any] = field(default_factory=dict)
    """Measured values (plain numbers and strings, for ``report.json``)."""

    def to_dict(self) -> dict[str, Any]:
        """``{"check", "ok", "message", "details"}`` for the report."""
        return {"check": self.check, "ok": self.ok, "message": self.message, "details": dict(self.details)}


def _sample_indices(n: int) -> list[int]:
    """First, middle and last frame of an ``n``-frame sequence (distinct, in order)."""
    return sorted({0, n // 2, n - 1})


def _read_raw(path: Path) -> np.ndarray | None:
    """The image at ``path`` as stored (any depth, any channels), or None when it cannot be read."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError:
        return None
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None


def _is_depth_like(image: np.ndarray | None) -> bool:
    """Whether ``image`` is a 16-bit single-channel image (what a depth PNG is)."""
    return image is not None and image.ndim == 2 and image.dtype == np.uint16


def _is_colour_like(image: np.ndarray | None) -> bool:
    """Whether ``image`` is an 8-bit image (what a colour image is)."""
    return image is not None and image.dtype == np.uint8


def check_depth_unit(seq: TumSequence) -> CheckResult:
    """Median valid depth of a few frames against `PLAUSIBLE_DEPTH_M` for ``dataset.depth_scale``. A TUM folder
    only: the other layouts say their unit, and ``dataset.depth_scale`` does not apply to them.

    Raises:
        DepthUnitError: the depth is implausible and no scale in `DEPTH_SCALES` makes it plausible.
    """
    name, scale = "depth_unit", float(seq.config.depth_scale)
    if seq.config.rgb_only:
        return CheckResult(name, True, "colour only: depth not read")
    if type(seq) is not TumSequence:
        return CheckResult(name, True, "the depth unit is the layout's")
    values = []
    undistorter = seq.undistorter
    for i in _sample_indices(len(seq)):
        raw = _read_raw(seq.depth_path(i))
        if _is_depth_like(raw):
            if undistorter is not None and raw.shape == (undistorter.height, undistorter.width):
                raw = undistorter.depth(raw)  # (the depth the run uses)
            values.append(raw[raw > 0])
    valid = np.concatenate(values) if values else np.zeros(0, np.uint16)
    if valid.size == 0:  # unreadable, not 16-bit (see check_swapped_lists) or empty: nothing to judge
        return CheckResult(name, True, "no valid depth in the sampled frames", {"frames_read": len(values)})
    raw_median = float(np.median(valid))
    median_m = raw_median / scale
    details: dict[str, Any] = {"depth_scale": scale, "median_raw": raw_median, "median_m": median_m}
    if PLAUSIBLE_DEPTH_M[0] <= median_m <= PLAUSIBLE_DEPTH_M[1]:
        return CheckResult(name, True, f"median depth {median_m:.2f} m", details)
    fits = [s for s in DEPTH_SCALES if SUGGESTED_DEPTH_M[0] <= raw_median / s <= SUGGESTED_DEPTH_M[1]]
    if not fits:
        raise DepthUnitError(
            f"{seq.root}: median depth {median_m:.3g} m with dataset.depth_scale={scale:g} (raw median "
            f"{raw_median:g}), and no depth scale among {', '.join(f'{s:g}' for s in DEPTH_SCALES)} gives a "
            "plausible 0.3-8 m: are the depth images depth maps?")
    best = min(fits, key=lambda s: abs(math.log(raw_median / s / 2.0)))
    details["suggested_depth_scale"] = best
    return CheckResult(
        name, False,
        f"median depth {median_m:.3g} m with dataset.depth_scale={scale:g} is implausible (expected "
        f"{PLAUSIBLE_DEPTH_M[0]:g}-{PLAUSIBLE_DEPTH_M[1]:g} m); with --set dataset.depth_scale={best:g} it is "
        f"{raw_median / best:.2f} m", details)


STRUCTURED_LIGHT_STEP = 2.85e-3
"""Depth step of a structured-light sensor (Kinect, Xtion) at depth ``z``: ``STRUCTURED_LIGHT_STEP * z^2`` metres
(an eighth of a pixel of disparity at a 580 px focal length and a 7.5 cm baseline); what real TUM, Bonn and
7-Scenes depth shows (docs/input.md)."""
MAX_STEP_RATIO = 2.5
"""`check_depth_steps` warns above this ratio of the measured steps to `STRUCTURED_LIGHT_STEP`'s: millimetres read
as 1/5000 m give about 5 (the depth is 5x too near, its steps 5x too coarse for where it seems to be), real
folders about 1."""


def depth_step_ratio(depths_m: list[np.ndarray]) -> float | None:
    """Median over 10 cm depth bands (with at least 20 distinct values) of the median gap between the distinct
    depths there, over `STRUCTURED_LIGHT_STEP` ``z^2``; None with no such band.

    Args:
        depths_m: (H, W) depth maps, metres, 0 = no reading.
    """
    v = np.concatenate([d[d > 0].astype(np.float64).ravel() for d in depths_m]) if depths_m else np.zeros(0)
    ratios = []
    for lo in np.arange(0.1, 8.0, 0.1):
        band = np.unique(v[(v >= lo) & (v < lo + 0.1)])
        if band.size >= 20:
            z = lo + 0.05
            ratios.append(float(np.median(np.diff(band))) / (STRUCTURED_LIGHT_STEP * z * z))
    return float(np.median(ratios)) if ratios else None


def check_depth_steps(seq: TumSequence) -> CheckResult:
    """Whether the depth's quantisation steps are too coarse for the depth they seem to be at (`depth_step_ratio`
    of up to 10 frames against `MAX_STEP_RATIO`): the sign of millimetre depth read at TUM's 5000 units per metre,
    which a median depth check cannot see (the scene is only 5x too near). A TUM folder only: the other layouts say
    their unit. Silent for depth without such steps (time-of-flight sensors, rendered depth)."""
    name, scale = "depth_steps", float(seq.config.depth_scale)
    if seq.config.rgb_only or type(seq) is not TumSequence:
        return CheckResult(name, True, "the depth unit is the layout's" if not seq.config.rgb_only else
                           "colour only: depth not read")
    depths = []
    for i in sorted({round(k) for k in np.linspace(0, len(seq) - 1, min(10, len(seq)))}):
        try:
            depths.append(seq.stored_depth_m(i))
        except CemslamError:
            continue
    ratio = depth_step_ratio(depths)
    details: dict[str, Any] = {"step_ratio": ratio, "frames_read": len(depths)}
    if ratio is None or ratio <= MAX_STEP_RATIO:
        return CheckResult(name, True, "depth steps as a structured-light sensor's" if ratio is not None else
                           "no depth steps to judge", details)
    best = min(DEPTH_SCALES, key=lambda s: abs(math.log(scale / ratio / s)))
    details["suggested_depth_scale"] = best
    return CheckResult(
        name, False,
        f"the depth steps are {ratio:.1f}x a structured-light sensor's at the depths they seem to be at: the depth "
        f"looks like another unit read with dataset.depth_scale={scale:g} (millimetres read as 1/5000 m make the "
        f"scene and the trajectory 5x too small); if so, --set dataset.depth_scale={best:g}", details)


def check_timestamp_unit(seq: TumSequence) -> CheckResult:
    """Frame rate from the median frame interval against `PLAUSIBLE_RATE_HZ` (timestamps must be seconds)."""
    return check_timestamps(seq.timestamps_s)


def check_timestamps(timestamps: np.ndarray) -> CheckResult:
    """`check_timestamp_unit` on the increasing frame timestamps ``timestamps`` ((N,), supposedly seconds)."""
    name = "timestamp_unit"
    dt = np.diff(np.asarray(timestamps, dtype=np.float64))
    if dt.size == 0:
        return CheckResult(name, True, "one frame: no frame interval")
    interval = float(np.median(dt))
    rate = 1.0 / interval if interval > 0 else math.inf
    details: dict[str, Any] = {"median_interval": interval, "frame_rate_hz": rate}
    if PLAUSIBLE_RATE_HZ[0] <= rate <= PLAUSIBLE_RATE_HZ[1]:
        return CheckResult(name, True, f"{rate:.1f} frames/s", details)
    unit = ""
    if rate < PLAUSIBLE_RATE_HZ[0]:
        fits = [(u, f) for u, f in TIME_UNITS if PLAUSIBLE_RATE_HZ[0] <= rate / f <= PLAUSIBLE_RATE_HZ[1]]
        if fits:
            u, f = min(fits, key=lambda uf: abs(math.log(rate / uf[1] / 30.0)))
            details.update(implied_unit=u, factor_to_s=f)
            unit = (f"; the timestamps look like {u} (x {f:g} gives {rate / f:.1f} frames/s): convert rgb.txt, "
                    "depth.txt and groundtruth.txt to seconds")
    return CheckResult(
        name, False,
        f"median frame interval {interval:.6g} 'seconds' means {rate:.3g} frames/s, implausible for a camera "
        f"(expected {PLAUSIBLE_RATE_HZ[0]:g}-{PLAUSIBLE_RATE_HZ[1]:g}){unit or '; timestamps must be seconds'}",
        details)


def _fov_deg(f: float, size: int) -> float:
    return math.degrees(2.0 * math.atan(size / 2.0 / f))


def _centre_offset(c: float, size: int) -> float:
    """Distance of the principal point coordinate ``c`` from the image centre, as a fraction of ``size``."""
    return abs(c - (size - 1) / 2.0) / size


def _intrinsics_problems(fx: float, fy: float, cx: float, cy: float, w: int, h: int, max_offset: float
                         ) -> list[str]:
    """What is implausible about ``fx fy cx cy`` (pixels) for a ``w`` x ``h`` image ([] when nothing)."""
    problems = []
    hfov = _fov_deg(fx, w)
    if not PLAUSIBLE_HFOV_DEG[0] <= hfov <= PLAUSIBLE_HFOV_DEG[1]:
        problems.append(f"horizontal field of view {hfov:.0f} deg (fx={fx:g} for width {w})")
    if not PLAUSIBLE_HFOV_DEG[0] * h / w <= _fov_deg(fy, h) <= PLAUSIBLE_HFOV_DEG[1]:
        problems.append(f"vertical field of view {_fov_deg(fy, h):.0f} deg (fy={fy:g} for height {h})")
    if _centre_offset(cx, w) > max_offset or _centre_offset(cy, h) > max_offset:
        problems.append(f"principal point ({cx:g}, {cy:g}) far from the centre of the {w}x{h} image")
    return problems


def check_intrinsics_fit(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> CheckResult:
    """Field of view (`PLAUSIBLE_HFOV_DEG`) and principal point (`MAX_CENTRE_OFFSET`) of ``fx fy cx cy`` (pixels)
    for a ``width`` x ``height`` image; suggests the values scaled by 2 or 0.5 when those fit (a calibration of
    another resolution)."""
    name = "intrinsics"
    details: dict[str, Any] = {"intrinsics": [fx, fy, cx, cy], "image_size": [width, height],
                               "hfov_deg": _fov_deg(fx, width)}
    problems = _intrinsics_problems(fx, fy, cx, cy, width, height, MAX_CENTRE_OFFSET)
    if not problems:
        return CheckResult(name, True, f"horizontal field of view {details['hfov_deg']:.0f} deg", details)
    hint = " (set the right ones with --intrinsics \"fx fy cx cy\" or calibration.txt)"
    for factor in (0.5, 2.0):
        K = Intrinsics(fx, fy, cx, cy, round(width / factor), round(height / factor)).scaled(factor)
        if not _intrinsics_problems(K.fx, K.fy, K.cx, K.cy, width, height, SCALED_CENTRE_OFFSET):
            values = f"{K.fx:.6g} {K.fy:.6g} {K.cx:.6g} {K.cy:.6g}"
            details.update(calibration_scale=1.0 / factor, suggested_intrinsics=[K.fx, K.fy, K.cx, K.cy])
            hint = (f"; they look like the calibration of images {'twice' if factor < 1 else 'half'} this size: "
                    f"try --intrinsics \"{values}\"")
            break
    return CheckResult(name, False, f"intrinsics do not fit the {width}x{height} images: "
                       + "; ".join(problems) + hint, details)


def check_sequence_intrinsics(seq: TumSequence) -> CheckResult:
    """`check_intrinsics_fit` on the sequence's intrinsics (``calibration.txt`` or ``dataset.intrinsics``)."""
    K = seq.intrinsics
    return check_intrinsics_fit(K.fx, K.fy, K.cx, K.cy, K.width, K.height)


def explain_calibration_error(seq: TumSequence, error: CalibrationError) -> CalibrationError:
    """``error`` (from `TumSequence.intrinsics`) with the scaled intrinsics appended when the calibration looks
    like that of a 2x larger or smaller image (its principal point then lies outside the image); else ``error``."""
    try:
        (fx, fy, cx, cy), _ = seq.calibration()
    except CalibrationError:
        return error
    image = _read_raw(seq.rgb_path(0))
    if image is None or not all(np.isfinite([fx, fy, cx, cy])) or fx <= 0 or fy <= 0:
        return error
    fit = check_intrinsics_fit(fx, fy, cx, cy, image.shape[1], image.shape[0])
    if "suggested_intrinsics" not in fit.details:
        return error
    return CalibrationError(f"{error}{fit.message[fit.message.index('; they look like'):]}")


def explain_sequence_error(root: Path, error: DatasetError) -> DatasetError:
    """``error`` (from opening the TUM folder ``root``, e.g. no rgb/depth timestamps match) with a note when the
    timestamps of ``rgb.txt`` are not seconds (`check_timestamps`); else ``error`` itself."""
    if type(error) is not DatasetError:
        return error
    try:
        timestamps, _ = read_list_file(root / "rgb.txt")
    except DatasetError:
        return error
    check = check_timestamps(timestamps)
    return error if check.ok else DatasetError(f"{error} ({check.message})")


def check_swapped_lists(seq: TumSequence) -> CheckResult:
    """Whether ``depth.txt`` lists 8-bit (colour) images or ``rgb.txt`` 16-bit single-channel (depth) images.

    The reader rejects such depth frames anyway (as unreadable, then 10 in a row stop the run): this check
    says why first.
    """
    name = "colour_depth_lists"
    if seq.config.rgb_only:
        return CheckResult(name, True, "colour only: depth not read")
    i = 0
    rgb = _read_raw(seq.rgb_path(i))
    depth = _read_raw(seq.depth_path(i))
    rgb_is_depth, depth_is_colour = _is_depth_like(rgb), _is_colour_like(depth)
    details = {"rgb_dtype": None if rgb is None else str(rgb.dtype), "rgb_channels": _channels(rgb),
               "depth_dtype": None if depth is None else str(depth.dtype), "depth_channels": _channels(depth)}
    if rgb_is_depth and depth_is_colour:
        what = ("rgb.txt and depth.txt look swapped: rgb.txt lists 16-bit single-channel images and depth.txt "
                "8-bit ones; swap the two file names (or the filename columns)")
    elif depth_is_colour:
        what = "depth.txt lists 8-bit images (colour?): depth must be 16-bit PNGs (metres x dataset.depth_scale)"
    elif rgb_is_depth:
        what = "rgb.txt lists 16-bit single-channel images (depth?): colour images must be 8-bit"
    else:
        return CheckResult(name, True, "rgb.txt lists colour images, depth.txt 16-bit depth images", details)
    return CheckResult(name, False, f"frame {i}: {what}", details)


def _channels(image: np.ndarray | None) -> int | None:
    return None if image is None else (1 if image.ndim == 2 else int(image.shape[2]))


def check_groundtruth_overlap(seq: TumSequence, gt: Trajectory | None, max_diff_s: float) -> CheckResult:
    """Whether the ground truth's time range covers any frame (within ``max_diff_s`` seconds)."""
    name = "groundtruth_overlap"
    if gt is None or len(gt) == 0:
        return CheckResult(name, True, "no ground truth")
    t = np.asarray(seq.timestamps_s, dtype=np.float64)
    g0, g1 = float(np.min(gt.timestamps_s)), float(np.max(gt.timestamps_s))
    covered = int(np.count_nonzero((t >= g0 - max_diff_s) & (t <= g1 + max_diff_s)))
    details = {"images_s": [float(t[0]), float(t[-1])], "groundtruth_s": [g0, g1], "frames_covered": covered}
    if covered:
        return CheckResult(name, True, f"ground truth covers {covered} of {t.size} frames", details)
    return CheckResult(
        name, False,
        f"groundtruth.txt covers {g0:.6f}-{g1:.6f} s but the images {t[0]:.6f}-{t[-1]:.6f} s: no frame has "
        "ground truth, so there will be no accuracy metrics (is it the ground truth of this sequence, in seconds?)",
        details)


def registration_frames(n: int) -> list[int]:
    """The `REGISTRATION_FRAMES` frames (evenly spread, first and last included) of an ``n``-frame sequence that
    `check_registration` reads."""
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, REGISTRATION_FRAMES))})


def check_registration(seq: TumSequence) -> CheckResult:
    """Whether depth lines up with colour: `judge_registration` of the `registration_frames`' offsets
    (`cemslam.io.registration.frame_offset`). Frames that cannot be read are left out (other checks and the run
    say why)."""
    if seq.config.rgb_only:
        return CheckResult("colour_depth_registration", True, "colour only: depth not read")
    offsets = []
    for i in registration_frames(len(seq)):
        try:
            frame = seq.frame(i)
        except CemslamError:
            continue
        if frame.depth_m is not None:
            K = frame.intrinsics
            offsets.append(frame_offset(frame.rgb, frame.depth_m, np.array([K.fx, K.fy, K.cx, K.cy])))
    return judge_registration(offsets)


def judge_registration(offsets: list[RegistrationOffset | None]) -> CheckResult:
    """Whether at least `MAX_FRAMES_OFF` of ``offsets`` (one per frame read; None: too few depth contours, left
    out) are off by more than `MAX_REGISTRATION_OFFSET_PX`: depth shifted against the colour, of another camera
    or of other times (with a moving camera); 7-Scenes' unregistered cameras (~10 % apart in scale) are not."""
    name = "colour_depth_registration"
    used = [o for o in offsets if o is not None]
    details: dict[str, Any] = {"frames_read": len(offsets), "frames_used": len(used),
                               "max_offset_px": MAX_REGISTRATION_OFFSET_PX, "work_width": WORK_WIDTH}
    if len(used) < MIN_REGISTRATION_FRAMES:
        return CheckResult(name, True, f"too few depth contours to judge ({len(used)} of {len(offsets)} frames)",
                           details)
    shifts = np.array([o.shift_px for o in used])
    median = float(np.median(shifts))
    off = int(np.count_nonzero(shifts > MAX_REGISTRATION_OFFSET_PX))
    details.update(median_offset_px=median, frames_off=off, offsets_px=[[o.dx, o.dy] for o in used],
                   median_zoom=float(np.median([o.zoom for o in used])))
    if off < MAX_FRAMES_OFF * len(used):
        return CheckResult(name, True, f"depth lines up with colour (median offset {median:.1f} px, {off} of "
                           f"{len(used)} frames off)", details)
    return CheckResult(
        name, False,
        f"depth and colour do not line up: in {off} of {len(used)} frames the depth's object outlines fit the "
        f"colour edges best more than {MAX_REGISTRATION_OFFSET_PX:g} px away (median {median:.0f} px, at a "
        f"{WORK_WIDTH} px wide copy): register the depth to the colour camera, or check that depth.txt pairs each "
        "colour image with the depth of the same time and camera", details)


def note_likely_cause(error: BaseException, results: list[CheckResult]) -> None:
    """Append the failed swapped-lists check (`check_swapped_lists`) of ``results`` to ``error``'s message: the
    likely cause of a run stopped by unreadable depth frames. The error keeps its type and attributes."""
    swapped = [r for r in results if r.check == "colour_depth_lists" and not r.ok]
    if swapped and isinstance(error, CemslamError) and error.args and isinstance(error.args[0], str):
        error.args = (f"{error.args[0]}; likely cause: {swapped[0].message}", *error.args[1:])


def run_input_checks(seq: TumSequence, gt: Trajectory | None, max_diff_s: float) -> list[CheckResult]:
    """Every check, in order; one warning per failed check.

    Args:
        gt: the sequence's ground truth, or None.
        max_diff_s: the evaluation's timestamp tolerance (``eval.max_diff_s``), seconds.

    Raises:
        DepthUnitError: see `check_depth_unit`.
        CalibrationError: the intrinsics are missing or invalid (`TumSequence.intrinsics`; with the scaled
            values when they look like another resolution's, see `explain_calibration_error`).
    """
    try:
        intrinsics = check_sequence_intrinsics(seq)
    except CalibrationError as e:
        raise explain_calibration_error(seq, e) from None
    results = [check_swapped_lists(seq), check_depth_unit(seq), check_depth_steps(seq), check_timestamp_unit(seq),
               intrinsics,
               check_groundtruth_overlap(seq, gt, max_diff_s), check_registration(seq)]
    for r in results:
        if not r.ok:
            log.warning("%s: %s", seq.root, r.message)
    return results
