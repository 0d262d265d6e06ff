"""Errors raised by the dataset-building library; the CLI turns them into one-line messages."""

from __future__ import annotations


class OneBevError(Exception):
    """Base of every error whose message is meant for the user as it is (one line, names the culprit)."""


class DataError(OneBevError):
    """An input file or folder is missing, corrupt or not what the format documents."""


class BadFrameError(DataError):
    """One frame cannot be built (a missing or corrupt image, label, ...); a build with ``skip_bad`` skips it."""

    def __init__(self, frame_id: str, reason: str):
        super().__init__(f"frame {frame_id}: {reason}")
        self.frame_id = frame_id
        self.reason = reason


class CalibrationError(OneBevError, ValueError):
    """A camera's calibration cannot describe a real camera (NaN, zero focal length, ...)."""


class ConfigError(OneBevError, ValueError):
    """A refused configuration value, named by its field (``sphere_radius``), never by a command-line flag.

    The CLI shows it as the flag the value came from (``--sphere-radius 0: ...``, see ``cli.errors``). A value of
    None is a missing one (``pretrained: needed ...``).
    """

    def __init__(self, field: str, value: object, reason: str):
        super().__init__(f"{field}: {reason}" if value is None else f"{field} {value}: {reason}")
        self.field = field
        self.value = value
        self.reason = reason
