"""Exception hierarchy. The CLI prints a `CemslamError` as one line and exits 1; anything else is a bug."""

from __future__ import annotations


class CemslamError(Exception):
    """Base of every error cemslam raises on purpose (bad input, bad configuration, ...)."""


class DatasetError(CemslamError):
    """A sequence folder, list file or image is missing, unreadable or inconsistent."""


class DepthUnitError(DatasetError):
    """The depth images are not depth in any usual unit: no ``dataset.depth_scale`` gives a plausible median."""


class FrameReadError(DatasetError):
    """One frame cannot be used (missing, truncated or unreadable image, wrong size or depth format).

    A run skips such a frame with a warning (``dataset.skip_bad_frames``) and stops only when
    ``dataset.max_consecutive_bad_frames`` frames in a row are bad.
    """

    def __init__(self, message: str, frame: int = -1) -> None:
        super().__init__(message)
        self.frame = frame
        """Position of the frame in the (strided) sequence, or -1."""


class CalibrationError(CemslamError):
    """Intrinsics are missing or invalid."""


class ConfigError(CemslamError):
    """A configuration file or `--set key=value` override is invalid."""


class TrajectoryError(CemslamError):
    """A trajectory file is malformed, or two trajectories cannot be associated."""


class OutputError(CemslamError):
    """The output folder or a map path cannot be created or written."""


class OutputLockedError(OutputError):
    """Another run is writing to the output folder (it holds the folder's lock file)."""


class TrackingError(CemslamError):
    """The front end could not estimate a motion (too few valid pixels, degenerate geometry)."""


class SynthError(CemslamError):
    """A synthetic sequence cannot be generated (output folder not empty, scene does not fit the config)."""
