"""posekit's exception types.

Every error posekit raises for a user's input derives from :class:`PosekitError`, so a
caller (the CLI among them) can tell a user's mistake from a bug with one ``except``.
Errors about values also derive from :class:`ValueError`, so code written against numpy or
scipy conventions keeps working.
"""

from __future__ import annotations

__all__ = [
    "CameraFileError",
    "ImageError",
    "InvalidInputError",
    "OutputError",
    "OutputExistsError",
    "PosekitError",
]


class PosekitError(Exception):
    """Base class of every error posekit raises for a user's input."""


class InvalidInputError(PosekitError, ValueError):
    """An argument has the wrong shape, type or value.

    The message has the form ``Expected <name> to <requirement>, got <what>.`` and, for a
    batch, names the first offending index.
    """


class CameraFileError(PosekitError, ValueError):
    """A camera calibration file is missing, unreadable or malformed.

    The message names the file, the key and what was expected.
    """


class ImageError(PosekitError, ValueError):
    """An image is missing, unreadable, corrupt, empty or of an unsupported type."""


class OutputError(PosekitError):
    """An output file or folder cannot be created or written; the message names it."""


class OutputExistsError(OutputError):
    """An output already exists and overwriting was not asked for."""
