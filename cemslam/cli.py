"""Command line: ``cemslam run``, ``cemslam eval``, ``cemslam synth``, ``cemslam train``, ``cemslam bench``.

Heavy libraries (torch, gtsam, open3d) are imported inside the commands so ``--help`` is instant.
Known problems (`CemslamError`) print one line and exit 1; anything else is a bug and shows a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

from cemslam.cli_synth import add_synth_parser
from cemslam.errors import CemslamError
from cemslam.frontend.registry import BENCH_DEFAULT, FRONT_ENDS, FRONTEND_METHODS
from cemslam.io.camera_presets import preset_names

LAYOUT_NAMES = ["tum", "7scenes", "scannet", "replica", "bag"]
"""The input layouts `cemslam.io.layouts` reads (``--format``; kept here so the CLI starts without NumPy)."""

T = TypeVar("T")


def _add_config_args(p: argparse.ArgumentParser, name: str = "", example: str = "frontend.flow.preset=fast",
                     config_file: bool = True) -> None:
    """Add ``--config FILE`` (unless ``config_file`` is False) and the repeatable ``--set KEY=VALUE``.

    Args:
        name: the config dataclass the keys belong to, for the help text (empty: the run `Config`).
        example: a ``KEY=VALUE`` for the help text.
    """
    keys = f"{name} " if name else ""
    if config_file:
        p.add_argument("--config", type=Path, help=f"TOML file of {name} keys overriding the defaults" if name
                       else "TOML file overriding the defaults (see configs/)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override one {keys}setting, e.g. --set {example} (repeatable; later wins)")


def _config_from_args(cls: type[T], args: argparse.Namespace, before: Sequence[str] = (),
                      after: Sequence[str] = ()) -> T:
    """The config dataclass ``cls`` from ``--config`` and ``--set``, between a command's own options turned into
    ``before`` and ``after`` overrides (later wins: ``before`` yields to ``--set``, ``after`` overrides it).

    Raises:
        ConfigError: unreadable file, unknown key, wrong type or invalid value.
    """
    from cemslam.config import load_dataclass

    return load_dataclass(cls, getattr(args, "config", None), [*before, *args.overrides, *after])


def _cmd_run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    import cemslam
    from cemslam.config import Config

    after = []
    if args.intrinsics:
        after.append("dataset.intrinsics=" + "[" + ",".join(args.intrinsics.replace(",", " ").split()) + "]")
    if args.camera:
        after.append(f"dataset.camera={args.camera!r}")
    if args.format:
        after.append(f"dataset.format={args.format!r}")
    if args.topics:
        after.append("dataset.topics=[" + ", ".join(f'"{t}"' for t in args.topics) + "]")
    if args.max_frames is not None:
        after.append(f"dataset.max_frames={args.max_frames}")
    if args.rgb_only:
        after.append("dataset.rgb_only=true")
    if args.depth_checkpoint is not None:
        after.append(f"mono_depth.checkpoint={str(args.depth_checkpoint)!r}")
    before = [f"frontend.method={args.frontend}"] if args.frontend is not None else []
    config = _config_from_args(Config, args, before, after)
    if not args.quiet:
        from cemslam.io.layouts import LAYOUTS, detect_format

        fmt = detect_format(args.sequence) if config.dataset.format == "auto" else config.dataset.format
        print(f"{args.sequence}: {LAYOUTS[fmt]}" + (" (detected)" if config.dataset.format == "auto" else ""))
    observer = None
    if args.rerun or args.rrd is not None:  # (the Rerun SDK is imported only here)
        from cemslam.slam.viewer import open_viewer

        observer = open_viewer(config.viewer, spawn=args.rerun, rrd=args.rrd)
    try:
        result = cemslam.run(
            args.sequence, args.out, config, map_path=args.map, observer=observer,
            progress=None if args.quiet else (lambda total: tqdm(total=total, unit="frame", desc="tracking")),
        )
    finally:
        if observer is not None:
            observer.close()
    r = result.report
    gaps, skipped = r.get("tracking_gaps") or [], r.get("skipped_frames") or []
    trouble = (f"; {len(gaps)} tracking gaps ({sum(g['n_frames'] for g in gaps)} frames bridged)" if gaps else "") + (
        f"; {len(skipped)} unreadable frames skipped" if skipped else "") + (
        f"; {r['repeated_frames']['n']} repeated frames interpolated" if r.get("repeated_frames", {}).get("n") else "")
    failed_checks = [c["check"] for c in r.get("input_checks") or [] if not c["ok"]]
    trouble += f"; input warnings: {', '.join(failed_checks)} (see report.md)" if failed_checks else ""
    print(f"{r['n_frames']} frames, {r['keyframes']} keyframes, {r['timing']['fps']:.1f} frames/s{trouble}; "
          f"outputs in {result.out_dir}")
    if r["metrics"]:
        for name in ("raw", "optimized"):
            m = r["metrics"][name]
            print(f"  {name:9s} ATE {m['ate']['rmse']:.4f} m   RPE/frame {m['rpe_per_frame']['trans_m']['rmse']:.4f} m "
                  f"{m['rpe_per_frame']['rot_deg']['rmse']:.3f} deg")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    import json

    from cemslam.evaluation.metrics import evaluate, format_metrics_table
    from cemslam.geometry.trajectory import detect_format, read_tum

    if args.ref is None and len(args.trajectories) != 2:
        args.eval_parser.error("give ESTIMATE GROUNDTRUTH, or --ref GROUNDTRUTH ESTIMATE [ESTIMATE ...]")
    if args.ref is not None:
        return _cmd_eval_compare(args, args.ref, args.trajectories)
    estimate, groundtruth = args.trajectories
    if (args.plot is not None or args.snippets is not None or args.format == "kitti"
            or (args.format == "auto" and "kitti" in {detect_format(estimate), detect_format(groundtruth)})):
        return _cmd_eval_compare(args, groundtruth, [estimate])
    est = read_tum(estimate)
    gt = read_tum(groundtruth)
    res = evaluate(est, gt, align=args.align, delta=args.delta, delta_unit=args.delta_unit, max_diff_s=args.max_diff)
    print(f"{res['n_matched']} of {res['n_est']} poses matched ground truth (max difference {args.max_diff} s); "
          f"ATE alignment: {args.align}")
    print(format_metrics_table({estimate.name: res}))
    if "rpe" in res:
        r = res["rpe"]
        print(f"RPE (delta {r['delta']} {r['delta_unit']}): trans RMSE {r['trans_m']['rmse']:.6f} m, "
              f"rot RMSE {r['rot_deg']['rmse']:.4f} deg over {r['n_pairs']} pairs")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


def _cmd_eval_compare(args: argparse.Namespace, groundtruth: Path, estimates: list[Path]) -> int:
    """``cemslam eval --ref GT EST ...``: one table of every estimate, JSON and plots."""
    import json

    from cemslam.errors import TrajectoryError
    from cemslam.evaluation.compare import compare, format_comparison, read_inputs
    from cemslam.io.atomic import write_atomic

    if args.snippets is not None and args.snippets < 2:
        args.eval_parser.error(f"--snippets must be at least 2, got {args.snippets}")
    if args.fps is not None and not args.fps > 0:
        args.eval_parser.error(f"--fps must be positive, got {args.fps}")
    inputs = read_inputs(groundtruth, estimates, args.format, args.fps)
    if not inputs.seconds and args.delta_unit == "s":
        raise TrajectoryError("--delta-unit s needs timestamps in seconds: KITTI poses have none, give --fps")
    result, ates = compare(inputs.gt, inputs.estimates, gt_path=groundtruth, gt_fmt=inputs.gt_fmt, align=args.align,
                           delta=args.delta, delta_unit=args.delta_unit, max_diff_s=args.max_diff,
                           per_second=inputs.seconds, fps=args.fps, snippets=args.snippets, notes=inputs.notes)
    pairing = f"timestamps within {args.max_diff} s" if inputs.seconds else "poses paired by index"
    print(f"reference {groundtruth} ({inputs.gt_fmt}, {len(inputs.gt)} poses), {len(estimates)} "
          f"estimate{'s' if len(estimates) > 1 else ''}, "
          f"{pairing}; ATE alignment: {args.align}; ratios to {inputs.estimates[0].name}")
    print(format_comparison(result))
    if args.snippets is not None:
        print(f"snippet ATE: all {args.snippets}-pose windows, each in its first camera's frame, scale-only alignment "
              f"(Zhou et al. 2017); SfMLearner value = window RMSE / sqrt({args.snippets})")
    for entry in result["estimates"]:
        if "rpe" in entry["metrics"]:
            r = entry["metrics"]["rpe"]
            print(f"{entry['name']}: RPE (delta {r['delta']} {r['delta_unit']}): trans RMSE {r['trans_m']['rmse']:.6f} m, "
                  f"rot RMSE {r['rot_deg']['rmse']:.4f} deg over {r['n_pairs']} pairs")
    for note in inputs.notes:
        print(f"note: {note}")
    if args.json:
        write_atomic(args.json, lambda tmp: tmp.write_text(json.dumps(result, indent=2) + "\n"))
    if args.plot is not None:
        from cemslam.evaluation.compare_plots import write_comparison_plots

        paths = write_comparison_plots(args.plot, inputs.gt, {e.name: e.trajectory for e in inputs.estimates}, ates,
                                       seconds=inputs.seconds)
        print("plots: " + ", ".join(str(p) for p in paths))
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    from cemslam.config_schema import reference_markdown, user_toml

    print(reference_markdown() if args.all else user_toml(), end="")
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from cemslam.config import load_config
    from cemslam.io.convert import convert_to_tum
    from cemslam.io.layouts import LAYOUTS

    overrides = []
    if args.format:
        overrides.append(f"dataset.format={args.format!r}")
    if args.camera:
        overrides.append(f"dataset.camera={args.camera!r}")
    if args.intrinsics:
        overrides.append("dataset.intrinsics=[" + ",".join(args.intrinsics.replace(",", " ").split()) + "]")
    if args.topics:
        overrides.append("dataset.topics=[" + ", ".join(f'"{t}"' for t in args.topics) + "]")
    res = convert_to_tum(args.sequence, args.out, load_config(None, overrides).dataset,
                         progress=None if args.quiet else (lambda n: tqdm(total=n, unit="frame", desc="converting")))
    print(f"{args.sequence}: {res.frames} frames of a {LAYOUTS[res.layout]}"
          f" written as a TUM folder in {args.out}" + (", with groundtruth.txt" if res.groundtruth else "")
          + (f"; {res.depth_clipped} depth pixels beyond 13.1 m written as no reading" if res.depth_clipped else ""))
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import os

    from cemslam.train.flow import TrainConfig, train

    after = _option_overrides(args, "network", "steps", "supervised_fraction")
    config = _config_from_args(TrainConfig, args, after=after)
    result = train(args.data, args.out, config, resume=args.resume, progress=not args.quiet)
    if int(os.environ.get("RANK", "0")) == 0:
        _print_trained(config.network, result, "RPE/frame {trans_rmse_m:.4f} m {rot_rmse_deg:.3f} deg over {n_pairs} pairs",
                       f"outputs in {result['out_dir']}")
    return 0


def _cmd_train_depth(args: argparse.Namespace) -> int:
    from cemslam.train.depth import DepthTrainConfig, train_depth

    config = _config_from_args(DepthTrainConfig, args, after=_option_overrides(args, "steps"))
    result = train_depth(args.data, args.out, config, resume=args.resume, progress=not args.quiet)
    _print_trained("depthnet", result, "AbsRel {abs_rel:.4f}, RMSE {rmse_m:.4f} m, delta<1.25 {delta1:.3f}",
                   f"inference checkpoint {result['exported']}")
    return 0


class _RenamedOption(argparse.Action):
    """An option's old spelling: stores into the new option's destination and logs a warning naming both."""

    def __init__(self, option_strings: Sequence[str], dest: str, new: str = "", **kwargs: Any) -> None:
        super().__init__(option_strings, dest, **kwargs)
        self.new = new

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        logging.getLogger(__name__).warning("%s is renamed %s; read as %s (the old name will go)", option_string,
                                            self.new, self.new)
        if isinstance(values, list) and isinstance(getattr(namespace, self.dest, None), list):  # (an append option)
            values = [*getattr(namespace, self.dest), *values]
        setattr(namespace, self.dest, values)


def add_renamed_option(p: argparse.ArgumentParser, old: str, new: str, append: bool = False, **kwargs: Any) -> None:
    """Accept ``old`` as a hidden, deprecated spelling of the option ``new`` (added before): it fills ``new``'s
    destination and warns. ``append``: ``new`` is an ``action="append"`` option (each use adds one value)."""
    dest = new.lstrip("-").replace("-", "_")
    p.add_argument(old, dest=dest, action=_RenamedOption, new=new, help=argparse.SUPPRESS, default=argparse.SUPPRESS,
                   nargs=1 if append else None, **kwargs)


def _option_overrides(args: argparse.Namespace, *names: str) -> list[str]:
    """``name=value`` overrides for the command-line options among ``names`` that were given."""
    return [f"{n}={getattr(args, n)}" for n in names if getattr(args, n) is not None]


def _print_trained(what: str, result: dict[str, Any], val_format: str, outputs: str) -> None:
    """The one-line summary of a training run; ``val_format`` formats ``result["val"]`` (when validated)."""
    v = result["val"]
    val = f"; val {val_format.format(**v)}" if v else ""
    print(f"trained {what} to step {result['step']}{val}; {outputs}")


def _cmd_bench(args: argparse.Namespace) -> int:
    from cemslam.bench import run_bench
    from cemslam.errors import ConfigError

    frontends = [f.strip() for f in args.frontends.split(",") if f.strip()]
    try:
        scaling_frames = [int(x) for x in args.scaling_frames.split(",")] if args.scaling_frames else None
    except ValueError:
        raise ConfigError(f"--scaling-frames expects comma-separated integers, got {args.scaling_frames!r}") from None
    result = run_bench(args.sequences, args.out, frontends, args.max_frames, args.overrides, scaling=args.scaling,
                       scaling_frames=scaling_frames, scaling_frontend=args.scaling_frontend,
                       command="cemslam " + " ".join(sys.argv[1:]), progress=not args.quiet)
    for seq in result["sequences"]:
        print(seq["sequence"])
        for r in seq["rows"]:
            m = r["metrics"].get("optimized") or {}
            rpe = m.get("rpe_frame_trans_m")
            print(f"  {r['frontend']:14s} {r['fps']:6.1f} frames/s  peak RSS {r['peak_rss_mb']:6.0f} MB  "
                  f"RPE/frame (optimized) {rpe if rpe is None else f'{rpe:.4f}'} m  loops {r['loop_closures']}")
    if "scaling" in result:
        s = result["scaling"]
        print(f"scaling ({s['frontend']}): peak RSS change {s.get('peak_rss_change', float('nan')):+.1%} "
              f"over the last step, time per frame ratio {s.get('time_per_frame_ratio', float('nan')):.2f}")
    print(f"bench.json, bench.md and plots in {args.out}")
    return 0


def _cmd_viz(args: argparse.Namespace) -> int:
    from cemslam.config import Config
    from cemslam.diagnostics.pair import compute_pair
    from cemslam.evaluation.viz import WARPS
    from cemslam.evaluation.viz_panels import PANEL_NAMES, write_pair
    from cemslam.frontend.flow_learned import BUNDLED_CEMNET2

    frontend = args.frontend or ("cemnet2" if BUNDLED_CEMNET2.is_file() else "classical")
    after = [f"frontend.checkpoint={str(args.checkpoint)!r}"] if args.checkpoint is not None else []
    config = _config_from_args(Config, args, [f"frontend.method={frontend}"], after)
    view = compute_pair(args.sequence, args.frames[0], args.frames[1], config)
    write_pair(view, args.out)
    means = view.mean_errors
    print(f"frames {view.frames[0]} -> {view.frames[1]} ({view.frontend}; layers: {view.layers}): "
          f"{len(PANEL_NAMES)} panels, overview.png and viz.json in {args.out}")
    for region in ("all", "static", "dynamic"):
        print(f"  mean photometric error, {region:7s} pixels: "
              + "  ".join(f"{k} {means[region][k]:.4f}" for k in WARPS))
    return 0


def _add_training_args(p: argparse.ArgumentParser, out_help: str) -> None:
    """The arguments every training command takes: data folders, run folder, steps, resume, quiet."""
    p.add_argument("data", type=Path, nargs="+", help="TUM RGB-D folders (split by train_range / val_range)")
    p.add_argument("--out", type=Path, required=True, help=out_help)
    p.add_argument("--steps", type=int, help="total optimisation steps")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint_last.pt")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cemslam", description="RGB-D visual odometry and SLAM (CeMNet + GTSAM)")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="track a TUM RGB-D folder; write raw/optimized trajectories and a report")
    p.add_argument("sequence", type=Path, help="TUM RGB-D folder (rgb.txt, depth.txt, rgb/, depth/, calibration.txt), "
                   "7-Scenes sequence folder (frame-XXXXXX.color.png, .depth.png, .pose.txt) or ROS bag (.bag, or a "
                   "ROS 2 bag folder)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created if needed)")
    p.add_argument("--intrinsics", help="'fx fy cx cy' in pixels, optionally followed by OpenCV distortion "
                   "coefficients 'k1 k2 p1 p2 [k3 ...]' (4, 5, 8, 12 or 14; the images are then undistorted); "
                   "instead of calibration.txt")
    p.add_argument("--camera", choices=preset_names(), help="a known camera's calibration instead of calibration.txt "
                   "(TUM Freiburg 1/2/3 with their distortion, 7-Scenes, Replica); a TUM folder without calibration.txt "
                   "whose name or rgb.txt names freiburg1/2/3 gets it without asking")
    p.add_argument("--format", choices=LAYOUT_NAMES, help="the input's layout (default: detected: rgb.txt is a TUM "
                   "folder, frame-XXXXXX.color.png files a 7-Scenes sequence, color/ and depth/ a ScanNet export, "
                   "results/frameXXXXXX.jpg a Replica sequence, a .bag file or a ROS 2 bag folder a bag)")
    p.add_argument("--topics", nargs=2, metavar=("RGB", "DEPTH"), help="a bag's colour and depth image topics "
                   "(default: found by message type and name)")
    p.add_argument("--max-frames", type=int, help="use only the first N frames")
    p.add_argument("--frontend", choices=FRONTEND_METHODS, default=None,
                   help="front end (default: classical, or the config's frontend.method): "
                        + "; ".join(f"{k.name}: {k.summary}" for k in FRONT_ENDS))
    p.add_argument("--map", type=Path, help="also write a fused map (.ply; mesh or, with --set map.kind=points, points)")
    p.add_argument("--rgb-only", action="store_true",
                   help="colour only: ignore depth.txt/depth/ (may be absent) and predict depth with the depth network")
    p.add_argument("--depth-checkpoint", type=Path,
                   help="depth network for --rgb-only (default: the bundled one; see cemslam train-depth)")
    p.add_argument("--rerun", action="store_true",
                   help="show the run live in the Rerun viewer (spawned; needs pip install \"cemslam[viewer]\")")
    p.add_argument("--rrd", type=Path, metavar="FILE",
                   help="save the run as a Rerun recording (open it with 'rerun FILE'; settings: viewer.*)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("eval", help="ATE and RPE of TUM or KITTI trajectories against ground truth, one or several "
                       "estimates in one table")
    p.add_argument("trajectories", type=Path, nargs="+", metavar="FILE",
                   help="ESTIMATE GROUNDTRUTH, or with --ref: the estimates (any number)")
    p.add_argument("--ref", type=Path, metavar="GROUNDTRUTH",
                   help="ground truth: compare every FILE against it (one table, ratios to the first estimate)")
    p.add_argument("--format", choices=["tum", "kitti", "auto"], default="auto",
                   help="trajectory format (default auto: 8 numbers per line = TUM 'timestamp tx ty tz qx qy qz qw', "
                        "12 = KITTI row-major 3x4 T_world_cam, poses paired by index)")
    p.add_argument("--fps", type=float, help="frame rate of KITTI files: pose k at k / FPS s (RPE per second, "
                   "mixing with TUM files); without it KITTI gets RPE per frame only")
    p.add_argument("--align", choices=["se3", "sim3", "none"], default="se3", help="ATE alignment (default se3)")
    p.add_argument("--delta", type=float, default=1, help="RPE pair distance (default 1)")
    p.add_argument("--delta-unit", choices=["f", "s"], default="f", help="frames or seconds (default f)")
    p.add_argument("--max-diff", type=float, default=0.02, help="timestamp association tolerance, s")
    p.add_argument("--snippets", type=int, metavar="N", help="also the snippet ATE of Zhou et al. 2017 (SfMLearner, "
                   "KITTI: N=5): every N-pose window, scale-only alignment; mean and std")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write DIR/ate_over_time.png (ATE error per pose over "
                   "time) and DIR/trajectories_top.png (top view, estimates aligned to ground truth)")
    p.add_argument("--json", type=Path, help="also write the metrics as JSON")
    p.set_defaults(func=_cmd_eval, eval_parser=p)

    p = sub.add_parser("config", help="print the settings a user sets with their defaults (configs/default.toml); "
                       "--all: every setting with its meaning (docs/configuration.md)")
    p.add_argument("--all", action="store_true", help="every setting, as the Markdown reference")
    p.set_defaults(func=_cmd_config)

    p = sub.add_parser("convert", help="write any sequence cemslam reads as a TUM RGB-D folder (colour copied, depth "
                       "lossless at 5000 units per metre, calibration.txt, groundtruth.txt)")
    p.add_argument("sequence", type=Path, help="input: a TUM folder, a 7-Scenes sequence folder or a ROS bag")
    p.add_argument("out", type=Path, help="the TUM folder to write (must not exist or be empty)")
    p.add_argument("--format", choices=LAYOUT_NAMES, help="the input's layout (default: detected)")
    p.add_argument("--topics", nargs=2, metavar=("RGB", "DEPTH"), help="a bag's colour and depth image topics")
    p.add_argument("--camera", choices=preset_names(), help="a known camera's calibration for the input")
    p.add_argument("--intrinsics", help="'fx fy cx cy [k1 k2 p1 p2 ...]' of the input, pixels")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_convert)

    add_synth_parser(sub)

    p = sub.add_parser("train", help="train Net_OF (cemnet), CeMNet^2 (cemnet2) or Net_POSE (posenet) on TUM folders")
    _add_training_args(p, "run folder: checkpoint, metrics.csv, curves.png")
    p.add_argument("--network", choices=["cemnet", "cemnet2", "posenet"],
                   help="network to train (default: cemnet; cemnet2: two-layer static/dynamic CeMNet^2)")
    add_renamed_option(p, "--model", "--network", choices=["cemnet", "cemnet2", "posenet"])
    p.add_argument("--supervised-fraction", type=float, help="fraction of training frames with pose supervision")
    _add_config_args(p, "TrainConfig", "batch_size=4 --set loss.mf=0.2")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("train-depth", help="train the monocular depth network of the RGB-only mode on TUM folders")
    _add_training_args(p, "run folder: checkpoint_last.pt, depth_net.pt, metrics.csv, curves.png")
    _add_config_args(p, "DepthTrainConfig", "batch_size=4")
    p.set_defaults(func=_cmd_train_depth)

    p = sub.add_parser("bench", help="accuracy, speed and memory of each front end (and the Open3D peers), one table")
    p.add_argument("sequences", type=Path, nargs="*", help="TUM RGB-D folders")
    p.add_argument("--out", type=Path, required=True, help="output folder: bench.json, bench.md, plots, runs/")
    p.add_argument("--frontends", default=",".join(BENCH_DEFAULT),
                   help=f"comma-separated front ends, of {', '.join(FRONTEND_METHODS)} (default: {','.join(BENCH_DEFAULT)})")
    p.add_argument("--max-frames", type=int, help="use only the first N frames of each sequence")
    p.add_argument("--scaling", type=Path, metavar="LONG_SEQ",
                   help="also run the scaling test on this long sequence (first 100, 1000, 10000 frames)")
    p.add_argument("--scaling-frames", help="frame counts of the scaling run (default 100,1000,10000)")
    p.add_argument("--scaling-frontend", choices=FRONTEND_METHODS, default="classical",
                   help="front end of the scaling run (default classical)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    _add_config_args(p, config_file=False)  # the same overrides for every run
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("viz", help="what the network sees for two frames: flow, motion fields, layers, warp errors (PNGs)")
    p.add_argument("sequence", type=Path, help="TUM RGB-D folder")
    p.add_argument("--frames", type=int, nargs=2, required=True, metavar=("I", "J"),
                   help="the two frames (positions in the sequence, from 0); the flow goes from I to J")
    p.add_argument("--out", type=Path, required=True, help="output folder: one PNG per panel, overview.png, viz.json")
    p.add_argument("--frontend", choices=[k.name for k in FRONT_ENDS if k.uses_flow], default=None,
                   help="flow source (default: cemnet2 when its bundled checkpoint exists, else classical); "
                        "classical and cemnet have no learned split: the layers are then the robust single fit's "
                        "inliers and outliers")
    p.add_argument("--checkpoint", type=Path, help="checkpoint of cemnet / cemnet2 (default: the bundled one)")
    _add_config_args(p)
    p.set_defaults(func=_cmd_viz)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``cemslam`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except CemslamError as e:
        # A run that stopped mid-way says where its partial trajectory went (see cemslam.slam.outputs.PARTIAL_FILES).
        partial = getattr(e, "partial_message", None)
        print(f"cemslam: error: {e}" + (f" ({partial})" if partial else ""), file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        partial = getattr(e, "partial_message", None)
        print("cemslam: interrupted" + (f": {partial}" if partial else ""), file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
