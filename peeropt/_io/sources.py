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
from .rosbag import load_rosbag

__all__ = ["Source", "SOURCES", "find_source", "load_source", "is_rosbag"]


class Source(NamedTuple):
    """A recording format: its `name`, `detect(path) -> bool` and its loader."""

    name: str
    detect: Callable[[Path], bool]
    load: Callable[..., object]


def is_rosbag(path: Path) -> bool:
    """A ROS 1 bag or MCAP file (by suffix), or a ROS 2 bag folder (with its metadata.yaml)."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() in (".bag", ".mcap")
    return path.is_dir() and (path / "metadata.yaml").is_file()


def load_rosbag_source(path: Path, *, images=None, masks=None, progress: bool = False, **options):
    """`load_rosbag` for `load_recording`: the bag's topics are options (`image_topic=` at least); an image
    folder or mask folder does not apply to a bag."""
    if images is not None or masks is not None:
        raise RecordingError(f"{path}: a ROS bag carries its own images; --images / --masks do not apply")
    if "image_topic" not in options:
        raise RecordingError(
            f"{path}: a ROS bag needs its image topic and pose source; convert it once with `peeropt convert-bag "
            f"{path} --out DIR --image-topic TOPIC (--pose-topic TOPIC | --world-frame FRAME)` and use DIR "
            "(or call peeropt.load_rosbag)")
    return load_rosbag(path, progress=progress, **options)


SOURCES: tuple[Source, ...] = (
    Source("colmap", is_colmap, load_colmap),
    Source("nerfstudio", is_transforms_json, load_transforms_json),
    Source("rosbag", is_rosbag, load_rosbag_source),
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
