"""Classical dense optical flow (OpenCV DIS), the flow source of the classical front end."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class ClassicalFlowConfig:
    """OpenCV DIS optical flow settings."""

    preset: str = "fast"
    """DIS preset: ``ultrafast`` | ``fast`` | ``medium``. The refinement after the flow stage makes the front end's
    accuracy independent of it (7-Scenes, per-frame RPE, frames 0-299 / 300-599: 0.00389 / 0.00517 m with each
    of the three), while DIS takes 0.6 / 1.2 / 6.6 ms per 320x240 pair (one core): ``fast`` is the default."""
    variational_iterations: int = -1
    """Override of the variational refinement iterations (-1: keep the preset's)."""

    def __post_init__(self) -> None:
        if self.preset not in _PRESETS:
            raise ValueError(f"flow preset must be one of {sorted(_PRESETS)}, got {self.preset!r}")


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
