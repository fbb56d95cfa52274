"""Exception hierarchy. The CLI prints a `CemslamError` as one line and exits 1; anything else is a bug."""

from __future__ import annotations


class CemslamError(Exception):
    """Base of every error cemslam raises on purpose (bad input, bad configuration, ...)."""


class DatasetError(CemslamError):
    """A sequence folder, list file or image is missing, unreadable or inconsistent."""


class CalibrationError(CemslamError):
    """Intrinsics are missing or invalid."""


class ConfigError(CemslamError):
    """A configuration file or `--set key=value` override is invalid."""


class TrajectoryError(CemslamError):
    """A trajectory file is malformed, or two trajectories cannot be associated."""


class TrackingError(CemslamError):
    """The front end could not estimate a motion (too few valid pixels, degenerate geometry)."""


class SynthError(CemslamError):
    """A synthetic sequence cannot be generated (output folder not empty, scene does not fit the config)."""
