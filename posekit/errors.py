"""posekit's exception types.

Every error posekit raises for a user's input derives from :class:`PosekitError`, so a
caller (the CLI among them) can tell a user's mistake from a bug with one ``except``.
Errors about values also derive from :class:`ValueError`, so code written against numpy or
scipy conventions keeps working.
"""

from __future__ import annotations

__all__ = [
    "CameraFileError",
    "EngineError",
    "ImageError",
    "InvalidInputError",
    "LayoutError",
    "OutputError",
    "OutputExistsError",
    "PosekitError",
    "UsageError",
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


class LayoutError(PosekitError, ValueError):
    """A layout file or mapping that cannot be used; the message names the file and tag."""


class UsageError(PosekitError):
    """A mistake in how posekit was called (a command line, a file of options): the CLI prints
    it in one line and exits with status 2."""


class OutputError(PosekitError):
    """An output file or folder cannot be created or written; the message names it."""


class OutputExistsError(OutputError):
    """An output already exists and overwriting was not asked for."""


class EngineError(PosekitError):
    """A batch engine cannot run: an optional package is missing, a scheduler cannot be
    reached or went away. The message names what is missing or the scheduler's address."""
