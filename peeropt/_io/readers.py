"""What the readers of other formats (COLMAP, nerfstudio) share: posed views and lenses to a `Recording`.

A reader turns its file into `View`s (an image file, an optional mask file, the pose as OpenCV `T_world_camera`)
and one `Lens` per view (pinhole intrinsics in peeropt's pixel convention plus a `Distortion`); `read_views`
reads the pixels and `finish` checks the sizes, removes the distortion and builds the `Recording`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._errors import RecordingError
from .distortion import Distortion, undistort_images
from .recordings import Recording, _index_dir, _load_masks, _read_all, _resolve, _stack_images

__all__ = ["Lens", "View", "read_views", "finish", "find_in", "NO_DISTORTION"]

NO_DISTORTION = Distortion()


class Lens(NamedTuple):
    """A camera: pinhole intrinsics in pixels (pixel (0, 0) centred at (0, 0)), the size they are for ((0, 0)
    when the file gives none) and the lens distortion; `label` names it in messages ("camera 2 (OPENCV)")."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: Distortion
    label: str


class View(NamedTuple):
    """One posed image: its file, optional mask file, `T_world_camera` (OpenCV axes), name, and `where` it was
    declared (for messages: "cameras.json: frame 3")."""

    file: Path
    mask: Path | None
    rotation: np.ndarray
    translation: np.ndarray
    name: str
    where: str


def find_in(directory: Path, names: Sequence[str], what: str) -> list[Path]:
    """Files for `names` in `directory`: by relative path, else by stem when the extension differs on disk."""
    table = _index_dir(directory)
    out = []
    for i, name in enumerate(names):
        exact = directory / name
        out.append(exact if exact.is_file() else _resolve(directory, Path(name).name, table, f"{what} {i}"))
    return out


def read_views(views: Sequence[View], source: str, *, masks_dir: Path | None = None,
               progress: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """The views' pixels (N, H, W, C) and alpha masks (N, H, W) or None, as stored (before undistortion).

    Masks come from `masks_dir` (matched by image file name or stem) when given, else from the views' mask files
    (all views or none).
    """
    if not views:
        raise RecordingError(f"{source}: the recording is empty (no posed images)")
    for i, v in enumerate(views):
        if not v.file.is_file():
            raise RecordingError(f"{v.file}: image {i} ({v.where}) not found")
    files = [v.file for v in views]
    images = _stack_images(_read_all(files, progress, "reading images"), files, source)
    if masks_dir is not None:
        mask_files = find_in(Path(masks_dir), [f.name for f in files], "mask for image")
    else:
        mask_files = [v.mask for v in views if v.mask is not None]
        if mask_files and len(mask_files) != len(views):
            raise RecordingError(f"{source}: {len(mask_files)} masks for {len(views)} images (give all or none)")
        for i, (v, m) in enumerate(zip(views, mask_files, strict=False)):
            if not m.is_file():
                raise RecordingError(f"{m}: mask of image {i} ({v.where}) not found")
    masks = _load_masks(mask_files, images.shape[1:3], progress) if mask_files else None
    return images, masks


def check_sizes(views: Sequence[View], lenses: Sequence[Lens], images: np.ndarray) -> None:
    """Each image must have the size its camera declares (where it declares one)."""
    h, w = images.shape[1:3]
    for i, (v, lens) in enumerate(zip(views, lenses, strict=True)):
        if (lens.width, lens.height) not in ((w, h), (0, 0)):
            raise RecordingError(
                f"{v.file}: image {i} ({v.where}) is {w}x{h} pixels but {lens.label} is {lens.width}x{lens.height}"
            )


def finish(views: Sequence[View], lenses: Sequence[Lens], images: np.ndarray, masks: np.ndarray | None,
           source: str, notes: Sequence[str] = ()) -> Recording:
    """Check the sizes, resample distorted images to pinhole ones (same fx, fy, cx, cy and size; see
    `distortion.undistort_images`) and build the `Recording`, with a note for each distorted camera."""
    check_sizes(views, lenses, images)
    K = np.array([[lens.fx, lens.fy, lens.cx, lens.cy] for lens in lenses], np.float64)
    notes = list(notes)
    distorted = {(lens.label, lens.distortion) for lens in lenses if not lens.distortion.is_zero}
    if distorted:
        images, masks = undistort_images(images, masks, K, [lens.distortion for lens in lenses])
        for label, dist in sorted(distorted, key=lambda x: x[0]):
            notes.append(f"images of {label} undistorted on load ({dist.describe()}) to pinhole images with the "
                         "same fx, fy, cx, cy and size; pixels without data have alpha 0")
    return Recording(
        images=images,
        rotation=np.stack([v.rotation for v in views]),
        translation=np.stack([v.translation for v in views]),
        fx=K[:, 0],
        fy=K[:, 1],
        cx=K[:, 2],
        cy=K[:, 3],
        masks=masks,
        names=tuple(v.name for v in views),
        source=source,
        notes=tuple(notes),
    )
