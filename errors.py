"""The one exception hierarchy of pcaflow.

Every error a user can cause (a bad file, a bad option) is a :class:`PcaflowError`; the CLI
prints its message on one line and exits non-zero, without a traceback. Messages name the file,
the position in it and what was expected. Text relayed from a third-party library (an SQL
schema, a YAML snippet) is folded onto that one line and shortened by :func:`one_line`.
"""

from __future__ import annotations

import os

#: Longest relayed third-party text kept in a message, in characters.
RELAYED_TEXT_CHARS = 200


def one_line(text: object, limit: int | None = None) -> str:
    """``text`` with every run of whitespace (newlines included) folded to one space.

    ``limit`` (characters) shortens it, ending in ``...``, for text relayed from other libraries.
    """
    s = " ".join(str(text).split())
    if limit is not None and len(s) > limit:
        s = s[: max(limit - 3, 0)].rstrip() + "..."
    return s


def relayed(exc: BaseException) -> str:
    """One short line describing a third-party exception: ``TypeName: message``."""
    msg = one_line(exc, RELAYED_TEXT_CHARS)
    name = type(exc).__name__
    return f"{name}: {msg}" if msg else name


class PcaflowError(Exception):
    """Base class of every error pcaflow raises on purpose; its message is always one line."""

    def __init__(self, *args):
        if args and isinstance(args[0], str):
            args = (one_line(args[0]),) + args[1:]
        super().__init__(*args)


class FileFormatError(PcaflowError):
    """A file could not be read: names the file and the position (line or byte offset)."""

    def __init__(self, path: str | os.PathLike | None, message: str, *, position: str | None = None):
        self.path = None if path is None else os.fspath(path)
        self.position = position
        self.detail = one_line(message)
        where = self.path if self.path is not None else "<input>"
        if position:
            where = f"{where}, {position}"
        super().__init__(f"{where}: {self.detail}")


class EventFileError(FileFormatError):
    """An event file is truncated, corrupt, unsorted or inconsistent with the sensor."""


class CalibrationError(FileFormatError):
    """A calibration file is missing or malformed, or its values are not plausible."""


class TrajectoryError(FileFormatError):
    """A trajectory / ground-truth / IMU file is missing or malformed."""


class ConfigError(PcaflowError):
    """An option or configuration value is out of range or inconsistent."""
