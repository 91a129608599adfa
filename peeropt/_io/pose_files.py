"""Writing corrected poses in the format they were read from: an AOS poses JSON or a peeropt manifest.

The writers copy the source document (its other keys and entries' fields are kept) and replace only the poses:
AOS entries get `M3x4 = [R_camera_world | t_camera_world]` (world -> camera, plain numbers); a manifest is
written with `units = "metres"`, `pose = "T_world_camera"`, `camera_axes = "opencv"` and each entry's image
and mask paths made relative to the new manifest's folder, so it loads the same images from wherever it lies.
Both are written atomically and never over an existing file without `force`.
"""

from __future__ import annotations

import copy
import json
import os
import tomllib
from pathlib import Path

import numpy as np

from .._errors import OutputPathError, RecordingError
from .files import atomic_path
from .recordings import MANIFEST_FORMAT, MANIFEST_VERSION, Recording

__all__ = ["pose_format", "save_poses", "POSE_FORMATS"]

POSE_FORMATS = {"aos": ".json", "manifest": ".toml"}


def pose_format(recording: Recording) -> str:
    """"aos" or "manifest": the format the recording's poses came from (by its `source`); a recording from
    elsewhere (simulated, built in memory) is written as AOS JSON."""
    src = recording.source or ""
    return "manifest" if src.lower().endswith(".toml") and Path(src).is_file() else "aos"


def save_poses(recording: Recording, path: str | os.PathLike, *, force: bool = False) -> Path:
    """Write the recording's poses to `path` in the format they were read from (`pose_format`).

    Args:
        recording: the recording (typically a `refine_poses` result); its source file, if there is one, is the
            template whose other contents are kept.
        path: a `.json` file for AOS poses, a `.toml` file for a manifest.
        force: overwrite an existing file.

    Returns:
        The path written.

    Raises:
        OutputPathError: the suffix does not suit the format; OutputExistsError: `path` exists and not `force`;
        RecordingError: the source document no longer matches the recording (another number of entries).
    """
    path = Path(path)
    fmt = pose_format(recording)
    if path.suffix.lower() != POSE_FORMATS[fmt]:
        raise OutputPathError(f"{path}: the poses were read as {fmt} and are written as {POSE_FORMATS[fmt]}, "
                              f"not {path.suffix or 'no suffix'}")
    text = _aos_text(recording) if fmt == "aos" else _manifest_text(recording, path)
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(text)
    return path


def _aos_matrix(R: np.ndarray, c: np.ndarray) -> list[list[float]]:
    """[R_camera_world | t_camera_world] of `T_world_camera` = (R, c), as plain floats."""
    Rcw = R.T
    t = -Rcw @ c
    return [[float(v) for v in Rcw[r]] + [float(t[r])] for r in range(3)]


def _aos_text(recording: Recording) -> str:
    doc = _source_document(recording, "aos")
    if doc is None:
        doc = {"images": [{"imagefile": n} for n in recording.names]}
    for e, R, c in zip(doc["images"], recording.rotation, recording.translation, strict=True):
        e["M3x4"] = _aos_matrix(R, c)
    return json.dumps(doc, indent=2)


def _manifest_text(recording: Recording, path: Path) -> str:
    import tomli_w

    doc = _source_document(recording, "manifest")
    base = Path(recording.source).parent
    head = doc.setdefault("recording", {})
    head.update({"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "units": "metres",
                 "pose": "T_world_camera", "camera_axes": "opencv"})
    out_dir = path.parent.resolve()
    for e, R, c in zip(doc["images"], recording.rotation, recording.translation, strict=True):
        e["rotation"] = [[float(v) for v in row] for row in R]
        e["translation"] = [float(v) for v in c]
        for key in ("file", "mask"):
            if key in e:
                e[key] = _relative(base / e[key], out_dir)
    return tomli_w.dumps(doc)


def _relative(target: Path, folder: Path) -> str:
    """`target` relative to `folder` where possible (else absolute), with forward slashes."""
    target = target.resolve()
    try:
        return Path(os.path.relpath(target, folder)).as_posix()
    except ValueError:  # another drive
        return target.as_posix()


def _source_document(recording: Recording, fmt: str) -> dict | None:
    """A copy of the source's document when it is a readable file of `fmt` with one entry per image."""
    src = recording.source
    if not src or not Path(src).is_file():
        if fmt == "manifest":
            raise RecordingError(f"{src}: the manifest the poses came from is gone; cannot write a manifest")
        return None
    try:
        text = Path(src).read_text()
        doc = tomllib.loads(text) if fmt == "manifest" else json.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{src}: cannot read the source of the poses again ({exc})") from exc
    entries = doc.get("images") if isinstance(doc, dict) else None
    if not isinstance(entries, list) or len(entries) != len(recording):
        raise RecordingError(f"{src}: has {len(entries) if isinstance(entries, list) else 'no'} image entries "
                             f"but the recording has {len(recording)} images")
    return copy.deepcopy(doc)
