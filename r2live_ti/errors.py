"""Typed exceptions. Messages say what was wrong and how to fix it; the CLI prints them on one line."""


class R2liveError(Exception):
    """Base of every error the library raises on purpose."""


class ConfigError(R2liveError):
    """A configuration file or value is invalid (unknown key, wrong type, out of range)."""


class DatasetError(R2liveError):
    """A recording cannot be opened or read (missing, unsupported format, unreadable)."""


class DecodeError(DatasetError):
    """One message could not be decoded; sources catch it, skip the message and count it."""


class CalibrationError(R2liveError):
    """Calibration is missing or inconsistent (extrinsics, intrinsics, noise parameters)."""


class InitializationError(R2liveError):
    """The estimator could not initialise (e.g. the platform never rests)."""


class EstimatorError(R2liveError):
    """The estimator diverged or was fed inconsistent data it cannot recover from."""


class RuntimeBackendError(R2liveError):
    """The requested Taichi backend is unavailable."""
