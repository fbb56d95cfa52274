"""One frame pair through the front end of a run's config, for `cemslam viz`: the data of its panels (`PairView`).

`compute_pair` reproduces the panels of the CeMNet paper's Fig. 3/4 for frames ``I`` and ``J`` of a sequence, at the
front end's working resolution, with the front end's own pieces: frames prepared by the front end of the config
(`cemslam.slam.frontends.make_odometry`), the flow of its flow source (`cemslam.frontend.flow_sources.make_flow`), the
fits of `cemslam.evaluation.viz.layer_fits` and the warp errors of `photometric_error`.

* global: one rigid fit (plain least squares) to every pixel with depth;
* static / dynamic: the two layers. With ``cemnet2`` they are Net_SEG's split (the dynamic mask of the flow
  source); without a learned split (``classical``, ``cemnet``) they are the inliers / outliers of the robust single
  fit (flow residual below ``3 frontend.robust_k_px``, the front end's inlier rule). Each layer gets its own
  ``MF†`` fit (`two_layer_fit`).
* photometric error of a warp ``U``: ``|I_J(x + U(x)) - I_I(x)|``, RGB in [0, 1], averaged over the channels.
* the moving-object evidence of ``cemnet2``: the mask the pair before (``I-1 -> I``) carries to frame I, as a run
  carries it, and what the front end's estimate leaves out after the evidence gate and the shift test.

This room sits above `cemslam.slam` (it builds the run's front end) and below the CLI; `cemslam.evaluation` only
computes on arrays and draws.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from cemslam.config import Config
from cemslam.errors import ConfigError, DatasetError
from cemslam.evaluation.viz import PairView, layer_fits, photometric_error, region_means
from cemslam.frontend.registry import FRONT_ENDS
from cemslam.geometry.lie import se3_inv, se3_log

__all__ = ["VIZ_FRONTENDS", "compute_pair"]

log = logging.getLogger(__name__)

VIZ_FRONTENDS = tuple(k.name for k in FRONT_ENDS if k.uses_flow)
"""Flow sources `compute_pair` can show (the Open3D peers compute no flow)."""


def compute_pair(sequence_dir: Path | str, i: int, j: int, config: Config) -> PairView:
    """The flow, motion fields, layers and warp errors of frames ``i`` and ``j`` of a sequence.

    Args:
        sequence_dir: any input `cemslam.io.layouts.open_sequence` reads.
        i, j: frame positions in the (strided) sequence of ``config.dataset``.
        config: the run config; ``frontend.method`` must be one of `VIZ_FRONTENDS`.

    Raises:
        ConfigError: a front end without flow, or a checkpoint that cannot be used.
        DatasetError: a frame out of range, unreadable, or without any usable depth (FrameReadError for a missing
            depth image).
    """
    from cemslam.frontend.flow_sources import make_flow
    from cemslam.io.layouts import open_sequence
    from cemslam.slam.depth import frame_depth
    from cemslam.slam.frontends import apply_runtime, make_odometry

    fcfg = config.frontend
    if fcfg.method not in VIZ_FRONTENDS:
        raise ConfigError(f"cemslam viz shows flow front ends ({', '.join(VIZ_FRONTENDS)}); "
                          f"frontend.method={fcfg.method} computes no flow")
    seq = open_sequence(sequence_dir, config.dataset)
    for name, k in (("I", i), ("J", j)):
        if not 0 <= k < len(seq):
            raise DatasetError(f"{seq.root}: frame {name}={k} out of range: the sequence has {len(seq)} frames "
                               f"(0-{len(seq) - 1})")
    apply_runtime(config)
    depth_fn = None
    if config.dataset.rgb_only:
        from cemslam.frontend.depth_predictor import DepthPredictor

        depth_fn = DepthPredictor(config.mono_depth.checkpoint or None)
    odometry = make_odometry(config)
    K = seq.intrinsics.as_array()
    prepared = []
    for k in (i, j):
        frame = seq.frame(k)
        prepared.append(odometry.prepare(frame.rgb, frame_depth(frame, depth_fn), K, k, frame.timestamp_s))
    ref, cur = prepared
    valid = (ref.depth_m > fcfg.depth_min_m) & (ref.depth_m < fcfg.depth_max_m)
    if int(valid.sum()) < 6:
        raise DatasetError(f"{seq.root}: frame I={i} has no usable depth ({int(valid.sum())} pixels between "
                           f"{fcfg.depth_min_m} and {fcfg.depth_max_m} m at working resolution): the motion fields need it")
    flow_fn = make_flow(fcfg)
    out = flow_fn(ref, cur)
    flow, learned = out if isinstance(out, tuple) else (out, None)
    carried = None
    if learned is not None and i > 0 and fcfg.dynamic.carry:
        # As in a run: the pair before (I-1 -> I) leaves its mask, and its pull, on frame I.
        before = seq.frame(i - 1)
        prev = odometry.prepare(before.rgb, frame_depth(before, depth_fn), K, i - 1, before.timestamp_s)
        flow_prev, learned_prev = flow_fn(prev, ref)
        odo_prev = odometry.track_with_flow(prev, ref, flow_prev, dynamic_mask=learned_prev)
        ref.dynamic_mask, ref.mover_pull = odo_prev.dynamic_mask, odo_prev.mover_pull
        carried = odo_prev.dynamic_mask
    inlier_px = 3.0 * fcfg.robust_k_px
    fields, twists, dynamic = layer_fits(flow, ref.depth_m, valid, ref.intrinsics, learned, inlier_px)
    layers = ("CeMNet^2 Net_SEG split" if learned is not None else
              f"no learned split with {fcfg.method}: robust single fit, inliers (static) / outliers (dynamic, "
              f"flow residual >= {inlier_px:g} px)")
    if ref.rgb is None or cur.rgb is None:
        raise ValueError("the front end's prepared frames carry no RGB")
    errors = {"flow": photometric_error(ref.rgb, cur.rgb, flow)}
    for name, f in fields.items():
        errors[name] = np.where(valid, photometric_error(ref.rgb, cur.rgb, f), np.nan).astype(np.float32)
    difference = np.abs(cur.rgb.astype(np.float32) - ref.rgb.astype(np.float32)).mean(axis=2) / 255.0
    static = ~dynamic
    odo = odometry.track_with_flow(ref, cur, flow, dynamic_mask=learned)
    view = PairView((i, j), fcfg.method, layers, ref.rgb, cur.rgb, valid, flow.astype(np.float32), fields, twists,
                    static, dynamic, difference.astype(np.float32), errors, region_means(errors, valid, static),
                    float(np.linalg.norm(flow, axis=2).max()),
                    se3_log(se3_inv(odo.T_ref_cur)) if odo.quality.ok else None, odo.quality.reason,
                    odo.reference_dynamic_mask, odo.quality.background_fit, carried, odo.quality.mover_shift_sigma,
                    odo.quality.mover_mask_dropped, odo.quality.mover_motion_gain)
    log.info("viz %s frames %d, %d: mean photometric error %s", seq.root, i, j, view.mean_errors["all"])
    return view
