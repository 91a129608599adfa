"""The errors and warnings peeropt raises."""

from __future__ import annotations

__all__ = [
    "PeeroptError", "RecordingError", "SurfaceError", "MaskError", "SceneError", "OutputExistsError", "PeeroptWarning",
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
    """An output exists already and `force` was not given."""


class PeeroptWarning(UserWarning):
    """A warning about a questionable but usable input."""
