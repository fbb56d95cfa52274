"""Classical dense optical flow (OpenCV DIS), the flow source of the classical front end."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import cv2
import numpy as np

from cemslam.validation import Choice, Range, validate

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class ClassicalFlowConfig:
    """OpenCV DIS optical flow settings."""

    preset: Annotated[str, Choice(*_PRESETS)] = "fast"
    """DIS preset: ``ultrafast`` | ``fast`` | ``medium``. The refinement after the flow stage makes the front end's
    accuracy independent of it, and ``fast`` costs little: the default. Measured effect: docs/tuning/frontend.md."""
    variational_iterations: Annotated[int, Range(ge=-1)] = -1
    """Override of the variational refinement iterations (-1: keep the preset's)."""

    def __post_init__(self) -> None:
        validate(self, "flow")


class ClassicalFlow:
    """Dense flow from one grey image to the next with OpenCV's DIS (Kroeger et al., ECCV 2016)."""

    def __init__(self, config: ClassicalFlowConfig | None = None) -> None:
        self.config = config or ClassicalFlowConfig()
        self._dis = cv2.DISOpticalFlow_create(_PRESETS[self.config.preset])
        if self.config.variational_iterations >= 0:
            self._dis.setVariationalRefinementIterations(self.config.variational_iterations)

    def __call__(self, gray0: np.ndarray, gray1: np.ndarray) -> np.ndarray:
        """Flow from ``gray0`` to ``gray1``.

        Args:
            gray0, gray1: (H, W) uint8 grey images.

        Returns:
            flow: (H, W, 2) float32 pixels, ``(u, v)``: pixel ``p`` of ``gray0`` moves to ``p + flow[p]``.
        """
        if gray0.ndim != 2 or gray0.shape != gray1.shape or gray0.dtype != np.uint8 or gray1.dtype != np.uint8:
            raise ValueError(f"expected two (H, W) uint8 images of one size, got {gray0.shape} {gray0.dtype}, "
                             f"{gray1.shape} {gray1.dtype}")
        return self._dis.calc(gray0, gray1, None)
