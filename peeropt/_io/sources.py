"""The recording formats `load_recording` recognises besides AOS JSON and peeropt manifests.

`SOURCES` lists them in the order they are tried: each entry names the format, says whether a path is one
(`detect`, cheap and never raising) and loads it (`load(path, *, images, masks, progress, **options)`). A new
reader is one more entry here. AOS poses and manifests stay `load_recording`'s own fallback.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

from .._errors import RecordingError
from .colmap import is_colmap, load_colmap
from .nerfstudio import is_transforms_json, load_transforms_json

__all__ = ["Source", "SOURCES", "find_source", "load_source"]


class Source(NamedTuple):
    """A recording format: its `name`, `detect(path) -> bool` and its loader."""

    name: str
    detect: Callable[[Path], bool]
    load: Callable[..., object]


SOURCES: tuple[Source, ...] = (
    Source("colmap", is_colmap, load_colmap),
    Source("nerfstudio", is_transforms_json, load_transforms_json),
)


def find_source(path: Path) -> Source | None:
    """The first source whose `detect` accepts `path`, or None (then it is AOS or a manifest)."""
    for source in SOURCES:
        if source.detect(path):
            return source
    return None


def load_source(source: Source, path: Path, **kwargs):
    """`source.load(path, **kwargs)`, refusing keyword options its loader does not take (a RecordingError)."""
    params = inspect.signature(source.load).parameters
    if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(k for k in kwargs if k not in params)
        if unknown:
            raise RecordingError(f"{path}: {source.name} recordings take no option {', '.join(unknown)}")
    return source.load(path, **kwargs)
