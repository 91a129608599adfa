"""The errors and warnings peeropt raises.

Every error a user can cause (a missing or malformed file, a bad index, an option out of range, an output that
exists already) is a `PeeroptError`; the command line reports those, and only those, as `peeropt CMD: error: ...`
with exit status 2. Most subclass a builtin too (`ValueError`, `FileNotFoundError`, ...), so that code catching
the builtin keeps working.
"""

from __future__ import annotations

__all__ = [
    "PeeroptError",
    "RecordingError",
    "SurfaceError",
    "MaskError",
    "SceneError",
    "OutputExistsError",
    "OutputPathError",
    "IndexOutOfRangeError",
    "OptionError",
    "RobotConfigError",
    "PeeroptWarning",
]


class PeeroptError(Exception):
    """Base class of peeropt's errors."""


class RecordingError(PeeroptError, ValueError):
    """A recording could not be loaded or is inconsistent: the message names the file, the index and why."""


class SurfaceError(PeeroptError, ValueError):
    """A focal surface is invalid for the given view (bad parameters, behind the camera, missed by the view)."""


class MaskError(PeeroptError, ValueError):
    """A mask is invalid: wrong size or range, or it removes every pixel of an image."""


class SceneError(PeeroptError, ValueError):
    """A scene description is invalid: the message names the file or table, the key and the value."""


class OutputExistsError(PeeroptError, FileExistsError):
    """An output exists already and `force` was not given.

    `path` is the output; the message says how to overwrite it (`force=True`, on the command line `--force`).
    """

    def __init__(self, path, message: str | None = None):
        self.path = path
        super().__init__(message or f"{path} exists already (use --force / force=True to overwrite it)")


class OutputPathError(PeeroptError, OSError):
    """An output cannot be written there: its folder is not a directory or not writable, or its suffix is wrong."""


class IndexOutOfRangeError(PeeroptError, IndexError):
    """An image (or other) index outside the valid range: the message names the index and the range."""


class OptionError(PeeroptError, ValueError):
    """An option or argument value out of its range: the message names the option, the value and the range."""


class RobotConfigError(PeeroptError, ValueError):
    """A robot config (TOML or its MJCF model) is malformed: the message names the file, key, value and range."""


class PeeroptWarning(UserWarning):
    """A warning about a questionable but usable input."""
