"""``cemslam synth``: its options and what they set in `SynthConfig` (kept out of `cemslam.cli`, which stays small).

Imports nothing heavy: the renderer (Open3D) is imported when the command runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_synth_parser(sub: Any) -> None:
    """Add the ``synth`` subcommand to ``sub`` (the ``add_subparsers`` object of the ``cemslam`` parser)."""
    p = sub.add_parser("synth", help="render a synthetic RGB-D sequence with exact ground truth (TUM layout)")
    p.add_argument("out", type=Path)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--moving-objects", type=int, default=0)
    p.add_argument("--moving-object-size", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                   help="half-extent range of the moving boxes, metres (default 0.1 0.22)")
    p.add_argument("--moving-object-speed", type=float, default=None, help="mean speed of the moving boxes, m/s")
    p.add_argument("--moving-object-freq", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                   help="frequency range of the moving boxes' paths, Hz (default 0.15 0.4)")
    p.add_argument("--camera-speed", type=float, default=None, help="mean camera speed, m/s (default 0.45)")
    p.add_argument("--motion-freq", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                   help="frequency range of the camera path's sinusoids, Hz (default 0.08 0.3; a shaken camera ~1)")
    p.add_argument("--rot-speed", type=float, default=None, metavar="DPS",
                   help="mean camera rotation speed, deg/s (default 20; hand-held: 50-100)")
    p.add_argument("--motion-blur", type=float, default=None, metavar="F",
                   help="shutter open for this fraction of the frame interval (0-1): colour motion-blurred over it "
                        "(default 0: sharp)")
    p.add_argument("--depth-noise", type=float, default=None, metavar="M",
                   help="Kinect-like depth noise: Gaussian, std M * z^2 metres (e.g. 0.003; default 0: exact depth)")
    p.add_argument("--blackout", type=int, nargs=2, metavar=("START", "END"), default=None,
                   help="frames START..END-1 all black with zero depth (tracking-loss test)")
    p.add_argument("--whip-pan", type=int, nargs=2, metavar=("START", "END"), default=None,
                   help="frames START..END-1: a fast pan of up to 90 deg and back (tracking-loss test)")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=run_synth)


_OPTION_FIELDS = {
    "moving_object_size": "moving_object_size_m", "moving_object_speed": "moving_object_speed_mps",
    "moving_object_freq": "moving_object_freq_hz", "camera_speed": "mean_speed_mps", "depth_noise": "depth_noise_m",
    "motion_freq": "motion_freq_hz", "rot_speed": "mean_rot_speed_dps", "motion_blur": "exposure",
    "blackout": "blackout", "whip_pan": "whip_pan",
}
"""The optional ``synth`` options (``args`` names) and the `SynthConfig` field each sets (its default when not given;
two-number options as tuples)."""


def run_synth(args: argparse.Namespace) -> int:
    """``cemslam synth``: render the sequence the options describe (a bad value is one `SynthError` line)."""
    from cemslam.errors import SynthError
    from cemslam.synth import SynthConfig, generate_sequence

    extra = {field: tuple(v) if isinstance(v, list) else v
             for option, field in _OPTION_FIELDS.items() if (v := getattr(args, option)) is not None}
    try:
        cfg = SynthConfig(n_frames=args.frames, width=args.width, height=args.height, seed=args.seed,
                          moving_objects=args.moving_objects, **extra)
    except ValueError as e:  # a bad option value: one line, exit 1
        raise SynthError(str(e)) from None
    out = generate_sequence(args.out, cfg, overwrite=args.overwrite)
    print(f"wrote {args.frames} synthetic frames to {out}")
    return 0
