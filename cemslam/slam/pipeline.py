"""The run: TUM folder -> front end (frame-to-frame and keyframe-to-frame) -> pose graph -> outputs.

`run_sequence` reads as its steps: read the sequence, lock the output folder, check the input (warnings
only), track it (`Tracker`), optimize, evaluate against the ground truth, write the outputs (and the map).
This package is the only one that knows both the front end and the back end.
"""

from __future__ import annotations

import array
import logging
import time
from collections.abc import Callable, MutableSequence, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cemslam.backend.compact import PoseMap
from cemslam.config import Config, config_to_toml
from cemslam.errors import CemslamError, DatasetError, TrajectoryError
from cemslam.evaluation.metrics import ate, evaluate
from cemslam.evaluation.report import markdown_report, plot_top_view, write_json
from cemslam.geometry.trajectory import Trajectory, write_tum
from cemslam.io.input_checks import explain_sequence_error, note_likely_cause, run_input_checks
from cemslam.io.layouts import open_sequence
from cemslam.io.run_lock import output_lock
from cemslam.io.tum import TumSequence
from cemslam.io.undistort import distortion_report
from cemslam.slam.depth import TimedDepthPredictor, frame_depth
from cemslam.slam.frontends import FrontEnd, apply_runtime, colour_factor, frontend_name, make_odometry
from cemslam.slam.map_output import write_fused_map
from cemslam.slam.observer import RunObserver
from cemslam.slam.outputs import (
    OUTPUT_FILES,
    PARTIAL_FILES,
    check_outputs_writable,
    partial_on_error,
    publish,
    staged_outputs,
)
from cemslam.slam.repeated import repeated_report, with_repeated_frames
from cemslam.slam.run_report import RunReport, RunTiming, loop_closures_report
from cemslam.slam.stream import prepared_stream
from cemslam.slam.tracker import Tracker
from cemslam.slam.tracking_loss import gaps_report

__all__ = ["OUTPUT_FILES", "PARTIAL_FILES", "FrontEnd", "RunResult", "Tracker", "apply_runtime", "make_odometry",
           "prepared_stream", "run_sequence"]

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What `run_sequence` produced."""

    out_dir: Path
    raw: Trajectory
    optimized: Trajectory
    report: dict[str, Any]
    files: list[Path] = field(default_factory=list)


EARLY_WORKER_MIN_FRAMES = 100
"""Runs of at least this many frames start the keyframe model's worker before the input checks, so the first keyframe
does not wait for its imports; a short run would only pay for them (measured: docs/tuning/startup.md)."""


def run_sequence(
    sequence_dir: Path | str,
    out_dir: Path | str,
    config: Config,
    progress: Callable[[int], Any] | None = None,
    map_path: Path | str | None = None,
    observer: RunObserver | None = None,
) -> RunResult:
    """Run the whole pipeline on a TUM RGB-D folder and write every output to ``out_dir``.

    Files are first written to a hidden staging folder inside ``out_dir`` and moved into place only
    when everything has succeeded, so a failed run leaves no half-written outputs and an earlier run's
    files untouched. Whether ``out_dir`` (and the map's folder) can be written is checked before tracking;
    the run then holds the folder's lock (`output_lock`: one run per folder) until it ends. Input that reads
    fine but looks wrong (depth unit, timestamp unit, intrinsics, swapped lists, ground truth of other times)
    is warned about before tracking (`run_input_checks`, listed under ``input_checks``).
    If tracking is interrupted (Ctrl-C) or fails, the poses so far are saved under the `PARTIAL_FILES`
    names and the exception is re-raised with a ``partial_message`` attribute saying where; so is a Ctrl-C
    later, until the outputs are in place (a Ctrl-C while they are moved waits for the moves; one while the
    map is written leaves the outputs complete and no map).

    Bad frames are skipped (``dataset.skip_bad_frames``; listed under ``skipped_frames``, no pose); lost
    tracking is bridged (`TrackingLossConfig`; listed under ``tracking_gaps``).

    Args:
        map_path: also write a fused map (``.ply``, see `MapConfig`) with the optimized poses.
        observer: told of the frames, keyframes, loop closures and results as they come (e.g. the Rerun viewer,
            `cemslam.slam.viewer`); the run is the same without.
        progress: optional callable that receives the number of frames (``total``) and returns an object
            with ``update(n)`` and ``close()`` (e.g. ``lambda total: tqdm(total=total)``).

    Raises:
        CemslamError: bad input (see `TumSequence`; depth in no usual unit, `DepthUnitError`), an empty
            sequence, too many bad frames in a row, an output folder that cannot be written (`OutputError`)
            or that another run is writing to (`OutputLockedError`).
        KeyboardInterrupt: Ctrl-C (after saving the partial trajectory).
    """
    sequence_dir, out_dir = Path(sequence_dir), Path(out_dir)
    map_file = Path(map_path) if map_path is not None else None
    apply_runtime(config)
    seq, gt = _read(sequence_dir, config)
    check_outputs_writable(out_dir, map_file)
    with output_lock(out_dir):  # one run per output folder
        return _run_locked(seq, gt, out_dir, config, progress, map_file, observer)


def _run_locked(seq: TumSequence, gt: Trajectory | None, out_dir: Path, config: Config,
                progress: Callable[[int], Any] | None, map_file: Path | None, observer: RunObserver | None = None
                ) -> RunResult:
    """`run_sequence` once the sequence is read and the output folder is checked and locked."""
    frame_ids = array.array("q")  # sequence position of each tracked frame (bad frames are skipped)
    # RGB-only: the depth network's prediction replaces sensor depth everywhere (tracking, keyframes, depth
    # fusion, loop closure, map), since all of them take the depth of the prepared frames.
    depth_fn = TimedDepthPredictor(config) if config.dataset.rgb_only else None
    colour = colour_factor(config, seq.intrinsics.width)  # (JPEG colour is decoded at the working size)
    tracker = Tracker(config, frame_loader=_frame_loader(seq, frame_ids, depth_fn, colour),
                      image_width=seq.intrinsics.width, observer=observer)
    # The keyframe model's worker process imports Open3D (~1 s) while the input is checked, not while the first
    # keyframes wait for it (a short run starts it at its first frame: the import would only slow its checks).
    if len(seq) >= EARLY_WORKER_MIN_FRAMES:
        tracker.start_workers()
    try:
        input_checks = run_input_checks(seq, gt, config.eval.max_diff_s)  # (warnings only; the data is unchanged)
    except BaseException:
        tracker.release_tracking_state()  # (stops the worker)
        raise
    if observer is not None:
        observer.on_start(seq, gt, frame_ids)
    log.info("running on %s: %d frames, intrinsics fx=%.2f fy=%.2f cx=%.2f cy=%.2f", seq.root, len(seq),
             *seq.intrinsics.as_array())

    # A Ctrl-C until the outputs are in place (tracking's own errors are saved by `_track_and_optimize`).
    with partial_on_error(out_dir, seq, tracker, frame_ids, catch=KeyboardInterrupt):
        try:
            T_world_cam_opt, timing = _track_and_optimize(seq, tracker, frame_ids, depth_fn, progress, out_dir,
                                                          colour)
        except CemslamError as e:  # e.g. every depth frame unreadable: say when swapped lists are the likely cause
            note_likely_cause(e, input_checks)
            raise
        ts = np.array(tracker.timestamps_s)
        optimized_tracked = Trajectory(ts, T_world_cam_opt.dense(len(ts)))  # (the same array: no copy)
        del T_world_cam_opt
        # The report frees the pose graph before the raw trajectory is read back and both get their repeated
        # frames, so that these (and the evaluation) reuse its memory instead of adding to the run's peak.
        report = _report(seq, tracker, frame_ids, timing, depth_fn, len(ts) + len(seq.repeated))
        raw = with_repeated_frames(Trajectory(ts, tracker.T_world_cam_raw.array()), seq.repeated)
        optimized = with_repeated_frames(optimized_tracked, seq.repeated)
        report.input_checks = [c.to_dict() for c in input_checks]
        report.lens_distortion = distortion_report(seq.distortion)

        T_gt_est = _evaluate(raw, optimized, gt, config, report)
        report_dict = report.to_dict()
        files = _write_outputs(out_dir, raw, optimized, gt, T_gt_est, config, report_dict)
    if map_file is not None:
        try:
            files.append(write_fused_map(seq, optimized_tracked, config, map_file, depth_fn, frame_ids,
                                         tracker.dynamic_mask))
        except KeyboardInterrupt as e:  # (the map is written atomically: no half-written file)
            e.partial_message = f"stopped after the outputs were written to {out_dir}; no map written"  # type: ignore[attr-defined]
            raise
        log.info("map written to %s", map_file)
    if observer is not None:
        observer.on_finish(raw, optimized, map_file)
    return RunResult(out_dir, raw, optimized, report_dict, files)


def _read(sequence_dir: Path, config: Config) -> tuple[TumSequence, Trajectory | None]:
    """The sequence (at least 2 frames) and its ground truth, if any."""
    try:
        seq = open_sequence(sequence_dir, config.dataset)
    except DatasetError as e:  # (with a note when the timestamps are not seconds)
        raise explain_sequence_error(sequence_dir, e) from None
    n = len(seq)
    if n < 2:
        raise CemslamError(f"{sequence_dir}: need at least 2 frames, found {n}")
    return seq, seq.groundtruth()


def _frame_loader(seq: TumSequence, frame_ids: Sequence[int], depth_fn: TimedDepthPredictor | None,
                  colour_factor: int) -> Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Re-reads tracker frame ``k`` (`FrameLoader`) through ``frame_ids`` (its sequence position), as the stream read
    it (``colour_factor``: `prepared_stream`)."""
    K = seq.intrinsics.as_array()

    def load_frame(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f = seq.frame(frame_ids[k], colour_factor)
        return f.rgb, frame_depth(f, depth_fn), K

    return load_frame


def _track_and_optimize(seq: TumSequence, tracker: Tracker, frame_ids: MutableSequence[int],
                        depth_fn: TimedDepthPredictor | None, progress: Callable[[int], Any] | None, out_dir: Path,
                        colour_factor: int) -> tuple[PoseMap, RunTiming]:
    """Stream every frame through ``tracker``, then its final optimisation (partial outputs when stopped);
    ``colour_factor`` as in `prepared_stream`.

    Returns:
        (4, 4) ``T_world_cam`` per tracker frame (`Tracker.finish`), and the timing.
    """
    n = len(seq)
    config = tracker.config
    bar = progress(n) if progress is not None else None
    t0 = time.perf_counter()
    frame_s = array.array("d")  # wall clock per frame, s: waiting for it (read, prepare, flow) + tracking it
    shown = 0  # frames of the sequence the progress bar has counted
    try:
        with partial_on_error(out_dir, seq, tracker, frame_ids):
            t_prev = t0
            for cur, flow in prepared_stream(seq, tracker.odometry, seq.intrinsics.as_array(),
                                             config.runtime.prefetch_frames, depth_fn, frame_ids, colour_factor,
                                             config.runtime.flow_thread):
                tracker.add_prepared(cur, flow)
                if tracker.observer is not None:
                    tracker.observer.on_frame(cur, flow, tracker.T_world_cam_est[-1])
                t_now = time.perf_counter()
                frame_s.append(t_now - t_prev)
                t_prev = t_now
                if bar is not None:  # by sequence position, so skipped (unreadable) frames advance it too
                    pos = frame_ids[len(tracker.timestamps_s) - 1] + 1  # (the prefetch thread reads ahead)
                    bar.update(pos - shown)
                    shown = pos
            if bar is not None and shown < n:  # trailing skipped frames
                bar.update(n - shown)
            if len(tracker.timestamps_s) < 2:
                raise CemslamError(f"{seq.root}: need at least 2 readable frames, found {len(tracker.timestamps_s)}")
            t_front = time.perf_counter() - t0
            T_world_cam_opt = tracker.finish()
    finally:
        if bar is not None:
            bar.close()
    t_total = time.perf_counter() - t0
    return T_world_cam_opt, RunTiming(t_total, t_front, frame_s, len(tracker.timestamps_s))


def _keyframe_marginals(tracker: Tracker) -> list[dict[str, Any]]:
    """Marginal standard deviations of the keyframe poses (``output.keyframe_marginals``, batch optimum only)."""
    config = tracker.config
    marginals: list[dict[str, Any]] = []
    if not (config.output.keyframe_marginals and (config.backend.final_batch or not config.backend.incremental)):
        return marginals
    try:
        for k in tracker.keyframe_indices:
            sig = np.sqrt(np.clip(np.diag(tracker.graph.marginal_covariance(k)), 0.0, None))
            marginals.append({"frame": k, "sigma_trans_m": sig[:3].tolist(),
                              "sigma_rot_deg": np.degrees(sig[3:]).tolist()})
    except RuntimeError as e:  # GTSAM's Cholesky on weak bridges beside stiff edges (tracking gaps)
        log.warning("keyframe marginals not computed (%s)", str(e).strip().splitlines()[0])
        marginals = []
    return marginals


def _report(seq: TumSequence, tracker: Tracker, frame_ids: Sequence[int], timing: RunTiming,
            depth_fn: TimedDepthPredictor | None, n_poses_written: int) -> RunReport:
    """The run's report (no metrics yet); reads the pose graph's last statistics, then frees the graph."""
    config = tracker.config
    quality = tracker.edges.summary("odometry")
    marginals = _keyframe_marginals(tracker)
    stats = tracker.graph.last_stats
    if config.backend.incremental:
        stats = {**stats, "incremental": tracker.graph.incremental_report()}
    tracker.release_graph()  # the evaluation and the outputs reuse its memory
    files = dict(OUTPUT_FILES)
    if not config.output.plot:
        files.pop("trajectory.png")
    return RunReport(
        sequence=str(seq.root),
        n_frames=len(tracker.timestamps_s),
        n_frames_in_sequence=len(seq),
        n_poses_written=n_poses_written,
        keyframes=len(tracker.keyframe_indices),
        timing=timing,
        frontend={
            "name": frontend_name(config) + (
                f"; depth predicted from RGB by DepthNet ({depth_fn.predictor.path})" if depth_fn else ""),
            "failures": tracker.failures,
            **quality,
            "keyframe_edges": tracker.edges.count("keyframe"),
        },
        backend={**stats, "gating": tracker.gate.report()},
        model=tracker.model_report(),
        depth=depth_fn.report() if depth_fn else {"source": "sensor"},
        tracking_gaps=gaps_report(tracker.gaps, tracker.timestamps_s, frame_ids, config.tracking_loss.bridge),
        skipped_frames=list(seq.skipped),
        repeated_frames=repeated_report(seq.repeated),
        keyframe_marginals=marginals,
        loop_closures=loop_closures_report(tracker.loops),
        files=files,
    )


def _evaluate(raw: Trajectory, optimized: Trajectory, gt: Trajectory | None, config: Config, report: RunReport
              ) -> np.ndarray | None:
    """Fill ``report.metrics`` (or ``metrics_error``) against the ground truth ``gt``, if any.

    Returns:
        The (4, 4) ATE alignment ``T_gt_est`` of the optimized trajectory (for the plot), or None.
    """
    if gt is None:
        return None
    ec = config.eval
    try:
        report.metrics = {
            "raw": evaluate(raw, gt, align=ec.align, max_diff_s=ec.max_diff_s),
            "optimized": evaluate(optimized, gt, align=ec.align, max_diff_s=ec.max_diff_s),
        }
        return ate(optimized, gt, align=ec.align, max_diff_s=ec.max_diff_s).T_gt_est_alignment
    except TrajectoryError as e:  # e.g. a run lost from start to end: keep the outputs, say why
        log.warning("no accuracy metrics: %s", e)
        report.metrics, report.metrics_error = None, str(e)
        return None


def _write_outputs(out_dir: Path, raw: Trajectory, optimized: Trajectory, gt: Trajectory | None,
                   T_gt_est: np.ndarray | None, config: Config, report: dict[str, Any]) -> list[Path]:
    """Write the report's ``files`` to a staging folder and move them into ``out_dir`` together."""
    with staged_outputs(out_dir) as stage:
        write_tum(stage / "trajectory_raw.tum", raw, header="cemslam raw front-end trajectory, T_world_cam")
        write_tum(stage / "trajectory_optimized.tum", optimized, header="cemslam optimized trajectory, T_world_cam")
        (stage / "config.toml").write_text(config_to_toml(config))
        if config.output.plot:
            plot_top_view(stage / "trajectory.png", raw, optimized, gt, T_gt_est)
        write_json(stage / "report.json", report)
        (stage / "report.md").write_text(markdown_report(report))
        return publish(stage, out_dir, report["files"])
