"""Run configuration: dataclasses with defaults in code, overridden by a TOML file, then by ``--set``.

Each component owns its config dataclass (`DatasetConfig`, `OdometryConfig`, `PoseGraphConfig`); this
module composes them into `Config`, loads any config dataclass from TOML plus ``--set`` overrides
(`load_dataclass`) and writes the resolved config (`config_to_toml`). Keys are dotted paths:
``frontend.flow.preset``, ``backend.robust_k``, ``keyframes.max_translation_m``. Values are checked by
the constraints each dataclass declares (`cemslam.validation`).
"""

from __future__ import annotations

import copy
import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, TypeVar

from cemslam.backend.loop_closure import LoopClosureConfig
from cemslam.backend.model_tracking import ModelTrackingConfig
from cemslam.backend.pose_graph import PoseGraphConfig
from cemslam.errors import ConfigError
from cemslam.frontend.flow_classical import ClassicalFlowConfig
from cemslam.frontend.odometry_config import OdometryConfig
from cemslam.frontend.odometry_open3d import Open3dOdometryConfig
from cemslam.io.tum import DatasetConfig
from cemslam.renamed_keys import both_given_error, move_renamed, renamed_keys, warn_renamed
from cemslam.validation import Choice, FieldError, Range, Validated, field_types, validate

T = TypeVar("T")


@dataclass
class KeyframeConfig(Validated):
    """When the pipeline starts a new keyframe (the reference that later frames are also tracked from)."""

    SECTION: ClassVar[str] = "keyframes"

    enabled: bool = True
    """Track each frame from the current keyframe as well as from its predecessor."""
    max_translation_m: Annotated[float, Range(gt=0)] = 0.08
    """New keyframe once the camera is this far from the keyframe, metres."""
    max_rotation_deg: Annotated[float, Range(gt=0)] = 6.0
    """New keyframe once the camera has turned this much from the keyframe, degrees."""
    max_frames: Annotated[int, Range(ge=2)] = 12
    """New keyframe after this many frames at most."""
    min_inlier_ratio: Annotated[float, Range(ge=0, le=1)] = 0.5
    """New keyframe when tracking from the keyframe has fewer inliers than this."""
    use_flow: bool = False
    """Compute flow for keyframe edges too; by default they are refined (photometric + depth) from the
    chained frame-to-frame estimate, which is already within the refinement's reach and costs no flow."""


GATED_KINDS = ("keyframe", "model", "loop")
CALIBRATED_KINDS = ("keyframe", "model")
"""The factor kinds whose covariance `gating.calibrate` scales: the ones that share the chain's images or poses."""


@dataclass
class GatingConfig(Validated):
    """The consistency gate (`cemslam.slam.consistency.ChainGate`): factors that disagree with the front-end chain
    by more than both covariances allow are rejected."""

    SECTION: ClassVar[str] = "gating"

    enabled: bool = True
    """Test keyframe and model factors (``kinds``) against the front-end chain before they enter the graph."""
    probability: Annotated[float, Range(gt=0, lt=1)] = 0.999
    """Reject a factor whose normalised squared disagreement with the chain exceeds this quantile of
    chi-square(6) (0.999: 22.46)."""
    kinds: list[str] = field(default_factory=lambda: ["keyframe", "model"])
    """The factor kinds tested, of ``keyframe``, ``model``, ``loop``. Loops are not tested by default: over the long
    stretch a loop bridges, the chain's covariance (its edges' errors taken as independent) understates its drift,
    and the loops have a verification of their own (`LoopRefinementConfig`). Measured: docs/tuning/gating.md."""
    calibrate: bool = True
    """Scale the covariances of keyframe and model factors by what their disagreement with the chain shows on this
    run (`cemslam.slam.covariance_calibration`); false: each enters with its own covariance. Loops keep theirs:
    over the long stretch a loop bridges, the chain's covariance is no reference (see ``kinds``)."""
    calibration_window: Annotated[int, Range(ge=1)] = 50
    """The last this many factors of a kind calibrate it."""
    calibration_min_factors: Annotated[int, Range(ge=1)] = 5
    """A kind is calibrated on its own once this many of its factors were compared with the chain (on the factors
    of every kind together before)."""
    max_scale: Annotated[float, Range(ge=1)] = 100.0
    """The calibrated scale of a covariance stays at or below this (standard deviations 10x)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        bad = [k for k in self.kinds if k not in GATED_KINDS]
        if bad:
            raise ValueError(f"gating.kinds: unknown kind(s) {bad}; choose from {list(GATED_KINDS)}")


@dataclass
class TrackingLossConfig(Validated):
    """What the pipeline does when the front end reports a failed pair (tracking loss).

    A lost frame gets its pose from a weak bridging factor, the run goes on, the gap (frame range and
    reason) is logged and listed in the report, and the first good pair after the gap re-anchors: its
    reference frame becomes a new keyframe, so nothing is tracked across the gap.
    """

    SECTION: ClassVar[str] = "tracking_loss"

    bridge: Annotated[str, Choice("constant_velocity", "identity")] = "constant_velocity"
    """Motion assumed over a lost pair: ``constant_velocity`` (the last good frame-to-frame motion) or
    ``identity`` (camera still)."""
    sigma_trans_m: Annotated[float, Range(gt=0)] = 0.5
    """Standard deviation of the bridging factor's translation, metres per lost frame."""
    sigma_rot_deg: Annotated[float, Range(gt=0, le=90)] = 30.0
    """Standard deviation of the bridging factor's rotation, degrees per lost frame."""
    max_speed_mps: Annotated[float, Range(ge=0)] = 3.0
    """A pair whose estimate moves the camera faster than this (translation over the frames' time difference, at
    least the median of the last frame intervals; m/s) is lost: a hand-held or robot-mounted RGB-D camera does not,
    and such an estimate is a failed one that the ``constant_velocity`` bridge would repeat (0: no limit)."""
    min_image_std: Annotated[float, Range(ge=0)] = 2.0
    """A pair is lost when either grey image (working resolution) has a smaller standard deviation, grey
    levels (0-255): an all-black or uniform frame gives zero flow, which would read as a still camera."""


@dataclass
class LoopRefinementConfig(Validated):
    """Dense verification of feature-based loop closures with the front end (flow + refinement)."""

    SECTION: ClassVar[str] = "loop_refinement"

    enabled: bool = True
    """Verify each feature-based loop closure densely before it enters the graph."""
    min_inlier_ratio: Annotated[float, Range(ge=0, le=1)] = 0.6
    """The dense estimate's inlier ratio must reach this."""
    max_disagreement_m: Annotated[float, Range(gt=0)] = 0.15
    max_disagreement_deg: Annotated[float, Range(gt=0)] = 8.0
    """The dense pose may move this far from the PnP pose at most."""
    cov_scale: Annotated[float, Range(gt=0)] = 1.0
    """Factor on the front end's covariance for loop edges."""
    robust: bool = True
    """Wrap loop edges in the back end's robust kernel."""
    flow: ClassicalFlowConfig = field(default_factory=lambda: ClassicalFlowConfig(preset="medium"))
    """DIS flow for the dense verification: views of a loop are far apart, so it keeps the more thorough preset
    even where the frame-to-frame flow uses a faster one."""


@dataclass
class EvalConfig(Validated):
    """How estimates are compared with ground truth."""

    SECTION: ClassVar[str] = "eval"

    align: Annotated[str, Choice("se3", "sim3", "none")] = "se3"
    """ATE alignment: ``se3`` (rigid, the default), ``sim3`` (with scale) or ``none``."""
    max_diff_s: Annotated[float, Range(gt=0)] = 0.02
    """Largest estimate/ground-truth timestamp difference, seconds."""


@dataclass
class OutputConfig(Validated):
    """What a run writes besides trajectories and reports."""

    SECTION: ClassVar[str] = "output"

    plot: bool = True
    """Write ``trajectory.png``."""
    keyframe_marginals: bool = True
    """Report the marginal standard deviations of every keyframe pose (GTSAM ``Marginals``)."""


@dataclass
class RuntimeConfig(Validated):
    """Process-wide settings applied by the pipeline."""

    SECTION: ClassVar[str] = "runtime"

    torch_threads: Annotated[int, Range(ge=1)] = 1
    """Threads for torch's CPU kernels. The front end's small solves are fastest single-threaded; more
    threads here fight OpenCV's pool for the same cores."""
    opencv_threads: Annotated[int, Range(ge=0)] = 1
    """Threads for OpenCV (0: OpenCV's default)."""
    prefetch_frames: Annotated[int, Range(ge=0)] = 3
    """Frames read, prepared and given flow ahead of tracking by a worker thread (0: no worker)."""
    flow_thread: bool = True
    """With ``prefetch_frames``: compute the flow in a thread of its own, one frame behind the one that reads and
    prepares the frames, so that reading overlaps a slow flow (the learned front ends' networks). The same frames and
    flows; one more prepared frame in memory (~3 MB at 320x240)."""
    model_process: bool = True
    """Run the keyframe model (`model.enabled`) in a worker process, off the tracking thread (p90 and p99 latency
    halve on two cores): each keyframe's model factor enters the pose graph at the next keyframe instead of at its
    own (see docs/tuning/backend.md). Not with ``model.every_frame``."""
    model_threads: Annotated[int, Range(ge=0)] = 1
    """Open3D's threads in the keyframe model's worker process (``model_process``; 0: one per core). Its fusion is the
    only multi-threaded step there; on two cores a second thread takes the tracking thread's core while it runs
    (measured: docs/tuning/backend.md)."""
    loop_search_thread: bool = True
    """Search and verify each keyframe's loop closures in a background thread while the next frames are tracked.
    Its closures enter the pose graph ``loop_search_lag`` keyframes later instead of at their own (see
    docs/tuning/backend.md)."""
    loop_search_lag: Annotated[int, Range(ge=1)] = 6
    """With ``loop_search_thread``: keyframe k's search is joined, and its closures enter the pose graph, at keyframe
    k + lag. 1: at the next keyframe, where a search slower than the keyframe interval stalls tracking; a longer lag
    lets a run of slow searches (a revisit, where every keyframe has many candidates) overlap the next keyframes'
    frames. Which keyframes search is the same at any lag; a search holds its keyframe (~4 MB at 320x240) until it
    has run."""


@dataclass
class MapConfig(Validated):
    """The fused map written with ``cemslam run --map OUT.ply`` (optimized poses)."""

    RENAMED_KEYS: ClassVar[dict[str, str]] = {"depth_trunc_m": "depth_max_m"}
    """Old key -> new key (`cemslam.renamed_keys`): the depth limit of the fusion, spelt like the others."""

    SECTION: ClassVar[str] = "map"

    kind: Annotated[str, Choice("mesh", "points")] = "mesh"
    """``mesh`` (TSDF fusion, Open3D) or ``points`` (voxel-downsampled point cloud, faster)."""
    voxel_m: Annotated[float, Range(gt=0)] = 0.01
    """Voxel size, metres."""
    frame_stride: Annotated[int, Range(ge=1)] = 5
    """Integrate every n-th frame."""
    depth_max_m: Annotated[float, Range(gt=0)] = 4.0
    """Depths beyond this are ignored, metres."""


@dataclass
class MonoDepthConfig(Validated):
    """The monocular depth network of the RGB-only mode (``dataset.rgb_only = true``, ``cemslam run --rgb-only``)."""

    SECTION: ClassVar[str] = "mono_depth"

    checkpoint: str = ""
    """Depth network checkpoint (``depth_net.pt`` from ``cemslam train-depth``); empty: the bundled one."""


@dataclass
class ViewerConfig(Validated):
    """What ``cemslam run --rerun`` (a live Rerun viewer) and ``--rrd FILE`` (a recording) log (`cemslam.slam.viewer`).

    The camera pose, keyframes and loop closures are logged as they come; the images (colour, depth, flow, dynamic
    mask) and the online trajectory every ``every``-th frame; all from a worker thread, so that logging never holds
    tracking up.
    """

    SECTION: ClassVar[str] = "viewer"

    every: Annotated[int, Range(ge=1)] = 5
    """Log the images (and the online trajectory so far) of every n-th frame."""
    depth: bool = True
    """Log the depth image."""
    flow: Annotated[str, Choice("hsv", "arrows", "off")] = "hsv"
    """The flow from the previous frame: ``hsv`` (an image: hue = direction, brightness = length), ``arrows``
    (subsampled arrows over the colour image) or ``off``."""
    flow_max_px: Annotated[float, Range(gt=0)] = 10.0
    """Flow length shown at full brightness (``hsv``), pixels at working resolution."""
    arrow_stride_px: Annotated[int, Range(ge=2)] = 16
    """Spacing of the flow arrows (``arrows``), pixels at working resolution."""
    jpeg_quality: Annotated[int, Range(ge=0, le=100)] = 85
    """JPEG quality of the colour and flow images (0: uncompressed)."""
    max_pending_images: Annotated[int, Range(ge=1)] = 4
    """Image frames waiting for the worker at most; later ones are dropped (and counted) until it catches up."""
    map: bool = True
    """Log the fused map at the end of the run (when one is written, ``--map``)."""
    port: Annotated[int, Range(ge=1, le=65535)] = 9876
    """Port of the viewer that ``--rerun`` spawns (or connects to, when one already listens there)."""


@dataclass
class Config:
    """Everything a run needs."""

    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    frontend: OdometryConfig = field(default_factory=OdometryConfig)
    open3d: Open3dOdometryConfig = field(default_factory=Open3dOdometryConfig)
    """Settings of the Open3D peers (``frontend.method = "open3d_legacy"`` / ``"open3d_tensor"``)."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    tracking_loss: TrackingLossConfig = field(default_factory=TrackingLossConfig)
    gating: GatingConfig = field(default_factory=GatingConfig)
    backend: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    loops: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    loop_refinement: LoopRefinementConfig = field(default_factory=LoopRefinementConfig)
    model: ModelTrackingConfig = field(default_factory=ModelTrackingConfig)
    """Keyframe-to-model alignment in the back end (`cemslam.backend.model_tracking`)."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    map: MapConfig = field(default_factory=MapConfig)
    mono_depth: MonoDepthConfig = field(default_factory=MonoDepthConfig)
    """Depth prediction replacing sensor depth everywhere when ``dataset.rgb_only`` is on."""
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
    """What ``--rerun`` / ``--rrd`` log (nothing is logged without them)."""

    def __post_init__(self) -> None:
        validate(self)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check/convert a TOML value to the annotated type ``tp``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key}: bad value {value!r}")
    if origin is list:
        (inner,) = typing.get_args(tp) or (Any,)
        if isinstance(value, str):
            value = value.replace(",", " ").split()
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return [_coerce(v, inner, key) for v in value]
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if tp is int or tp is float:
        what, accepted = ("an integer", int | str) if tp is int else ("a number", int | float | str)
        if isinstance(value, bool) or not isinstance(value, accepted):
            raise ConfigError(f"{key}: expected {what}, got {value!r}")
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{key}: expected {what}, got {value!r}") from None
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported config type {tp}")


def _merge(obj: Any, data: dict[str, Any], prefix: str) -> Any:
    """A copy of dataclass ``obj`` with ``data`` merged in (recursively), validated by ``__post_init__``."""
    types_ = field_types(type(obj))
    changes: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if k not in types_:
            known = ', '.join(sorted(types_))
            raise ConfigError(f"unknown config key {key!r} (known under {prefix or 'top level'}: {known})")
        current = getattr(obj, k)
        if dataclasses.is_dataclass(current):
            if not isinstance(v, dict):
                raise ConfigError(f"{key}: expected a table of settings, got {v!r}")
            changes[k] = _merge(current, v, f"{key}.")
        else:
            changes[k] = _coerce(v, types_[k][0], key)
    try:
        return dataclasses.replace(obj, **changes)
    except FieldError as e:  # named by its full dotted key here, wherever the section is mounted
        message = e.message(prefix + e.name) if e.owner is type(obj) else str(e)
        raise ConfigError(f"invalid configuration: {message}") from None
    except ValueError as e:
        raise ConfigError(f"invalid configuration: {e}") from None


def parse_override(item: str) -> dict[str, Any]:
    """``"a.b.c=value"`` -> ``{"a": {"b": {"c": value}}}``; the value is read as TOML, else as a string."""
    if "=" not in item:
        raise ConfigError(f"--set expects key=value, got {item!r}")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set: bad key in {item!r}")
    try:
        value: Any = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def _read_toml(path: Path) -> dict[str, Any]:
    """The tables of the TOML file ``path``; `ConfigError` naming it when it is missing or not TOML."""
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None


def _update(dst: dict[str, Any], src: dict[str, Any]) -> None:
    """Deep-merge the nested dict ``src`` into ``dst`` (tables merge, anything else replaces)."""
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _update(dst[k], v)
        else:
            dst[k] = v


def load_dataclass(cls: type[T], path: Path | str | None = None, overrides: list[str] | None = None,
                   base: T | None = None) -> T:
    """A config dataclass ``cls``: its defaults (or ``base``), then the TOML file at ``path`` (if any), then
    each ``key=value`` override in order (later wins).

    The file and the overrides are combined first and validated once, so interdependent keys (e.g.
    ``range_unit`` and the ranges of a training config) may be given in any order.

    A renamed key (`cemslam.renamed_keys`, the ``RENAMED_KEYS`` of ``cls`` and its sections) is read as its new key
    and logs one warning; the file, or the overrides together, giving both its old and its new key is an error.

    Raises:
        ConfigError: unreadable file, unknown key, wrong type or invalid value, a renamed key given twice.
    """
    table = renamed_keys(cls)
    data: dict[str, Any] = {}
    if path is not None:
        from_file = _read_toml(Path(path))
        for old, new in move_renamed(table, from_file, str(path)):
            warn_renamed(old, new, str(path))
        _update(data, from_file)
    by_old: dict[str, str] = {}  # new key -> its old key, for the keys the overrides give by their old name
    given: set[str] = set()  # the keys the overrides give by their own name
    for item in overrides or []:
        one = parse_override(item)
        moved = move_renamed(table, one, "--set")
        by_old.update((new, old) for old, new in moved)
        if not moved:
            given.add(item.split("=", 1)[0].strip())
        _update(data, one)
    for new, old in by_old.items():
        if new in given:
            raise both_given_error(old, new, "--set")
        warn_renamed(old, new, "--set")
    return _merge(base if base is not None else cls(), data, "")


def config_from_record(base: T, recorded: dict[str, Any]) -> T:
    """``base`` with the nested settings ``recorded`` merged in: a config written down earlier (a checkpoint's),
    its renamed keys read as their new ones without a warning (a record, not a user's setting).

    Raises:
        ConfigError: an unknown key, a wrong type or an invalid value.
    """
    data = copy.deepcopy(recorded)
    move_renamed(renamed_keys(type(base)), data, "the recorded config")
    return _merge(base, data, "")


def load_config(path: Path | str | None = None, overrides: list[str] | None = None, base: Config | None = None) -> Config:
    """The run `Config` (see `load_dataclass`)."""
    return load_dataclass(Config, path, overrides, base)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def config_to_toml(cfg: Any) -> str:
    """The resolved config as TOML text (``None`` values are omitted: they mean "use the default")."""
    lines: list[str] = []

    def table(obj: Any, name: str) -> None:
        scalars = [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]
        subs = [(k, v) for k, v in scalars if dataclasses.is_dataclass(v)]
        plain = [(k, v) for k, v in scalars if not dataclasses.is_dataclass(v) and v is not None]
        if name and plain:
            lines.append(f"[{name}]")
        for k, v in plain:
            lines.append(f"{k} = {_toml_value(v)}")
        if plain:
            lines.append("")
        for k, v in subs:
            table(v, f"{name}.{k}" if name else k)

    table(cfg, "")
    return "\n".join(lines).rstrip() + "\n"
