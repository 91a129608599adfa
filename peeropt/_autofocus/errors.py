"""The error autofocus and the focus measures raise for arguments a user can get wrong."""

from __future__ import annotations

from .._errors import PeeroptError

__all__ = ["AutofocusError"]


class AutofocusError(PeeroptError, ValueError):
    """An autofocus option or focus-measure argument is invalid: the message names it, its value and the
    allowed values."""
