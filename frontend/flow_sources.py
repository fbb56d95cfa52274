"""Flow sources of the flow front ends: `make_flow` builds the dense flow of ``config.method`` for a frame pair.

``classical`` is OpenCV's DIS flow on the grey images, ``cemnet`` the learned Net_OF's flow on the colour images,
``cemnet2`` Net_OF with Net_SEG's static/dynamic layers (flow plus a dynamic mask of the reference frame; the flow
from DIS when ``config.cemnet2_flow`` is ``classical``). The learned ones import torch only when built.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cemslam.frontend.flow_classical import ClassicalFlow
from cemslam.frontend.frames import PreparedFrame
from cemslam.frontend.odometry_config import OdometryConfig

__all__ = ["FlowFn", "make_flow"]

FlowFn = Callable[[PreparedFrame, PreparedFrame], np.ndarray]
"""A flow source: ``(ref, cur) -> (h, w, 2) float32`` pixels at working resolution (``cemnet2``'s returns
``(flow, dynamic mask)``, the mask (h, w) bool on ``ref``)."""


def make_flow(config: OdometryConfig) -> FlowFn:
    """A new flow source of ``config.method`` (one per thread: they hold per-instance buffers)."""
    if config.method == "cemnet2":
        from cemslam.frontend.flow_learned import LearnedFlowSeg

        seg_net = LearnedFlowSeg(config.checkpoint or None)
        dis_seg = ClassicalFlow(config.flow) if config.cemnet2_flow == "classical" else None

        def learned_seg(ref: PreparedFrame, cur: PreparedFrame) -> tuple[np.ndarray, np.ndarray]:
            if ref.rgb is None or cur.rgb is None:
                raise ValueError("learned flow needs PreparedFrame.rgb (made by RgbdOdometry.prepare)")
            flow, dyn = seg_net(ref.rgb, cur.rgb, ref.depth_m, ref.intrinsics)
            if dis_seg is not None:  # Net_SEG's layers on Net_OF's flow; the estimate (and the gate) on DIS flow
                flow = dis_seg(ref.gray, cur.gray)
            return flow, dyn

        return learned_seg  # type: ignore[return-value]  (flow plus Net_SEG's dynamic mask of the reference frame)
    if config.method == "cemnet":
        from cemslam.frontend.flow_learned import LearnedFlow

        net = LearnedFlow(config.checkpoint or None)

        def learned(ref: PreparedFrame, cur: PreparedFrame) -> np.ndarray:
            if ref.rgb is None or cur.rgb is None:
                raise ValueError("learned flow needs PreparedFrame.rgb (made by RgbdOdometry.prepare)")
            return net(ref.rgb, cur.rgb)

        return learned
    dis = ClassicalFlow(config.flow)
    return lambda ref, cur: dis(ref.gray, cur.gray)
