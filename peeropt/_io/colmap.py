"""COLMAP sparse models, binary or text, read through `pycolmap` (the `colmap` extra).

Conventions mapped (COLMAP's documentation, "Output format" and "Camera models"):
- Poses: COLMAP stores `cam_from_world` (world -> camera, `X_camera = R X_world + t`); peeropt keeps
  `T_world_camera = (Rᵀ, -Rᵀ t)`. COLMAP's camera axes are OpenCV's (x right, y down, z forward), so no axis flip.
  Lengths are in the model's units: metres only if the reconstruction was scaled or geo-registered.
- Pixels: COLMAP puts the centre of the top-left pixel at (0.5, 0.5); peeropt at (0, 0): `cx = cx_colmap - 0.5`,
  `cy = cy_colmap - 0.5`; focal lengths are unchanged.
- Camera models: SIMPLE_PINHOLE, PINHOLE; SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV (OpenCV's radial-tangential /
  rational model); OPENCV_FISHEYE, SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE (OpenCV's fisheye model). Distorted
  images are resampled on load to pinhole images with the same fx, fy, cx, cy (see `distortion`).
- Images: registered images (with a pose) in the order of their names; names are paths inside the image folder.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._errors import RecordingError
from .distortion import Distortion
from .readers import NO_DISTORTION, Lens, View, finish, read_views
from .recordings import Recording

__all__ = ["load_colmap", "is_colmap", "find_colmap_model", "COLMAP_MODELS"]

_REQUIRED = ("cameras", "images", "points3D")
_NAMES = (*_REQUIRED, "rigs", "frames")


def _radtan(*k) -> Distortion:
    return Distortion("radtan", k)


def _fisheye(*k) -> Distortion:
    return Distortion("fisheye", k)


# Model name -> params -> (fx, fy, cx, cy, distortion), cx and cy in COLMAP's pixel convention.
COLMAP_MODELS = {
    "SIMPLE_PINHOLE": lambda f, cx, cy: (f, f, cx, cy, NO_DISTORTION),
    "PINHOLE": lambda fx, fy, cx, cy: (fx, fy, cx, cy, NO_DISTORTION),
    "SIMPLE_RADIAL": lambda f, cx, cy, k: (f, f, cx, cy, _radtan(k, 0, 0, 0)),
    "RADIAL": lambda f, cx, cy, k1, k2: (f, f, cx, cy, _radtan(k1, k2, 0, 0)),
    "OPENCV": lambda fx, fy, cx, cy, k1, k2, p1, p2: (fx, fy, cx, cy, _radtan(k1, k2, p1, p2)),
    "FULL_OPENCV": lambda fx, fy, cx, cy, *k: (fx, fy, cx, cy, _radtan(*k)),
    "OPENCV_FISHEYE": lambda fx, fy, cx, cy, *k: (fx, fy, cx, cy, _fisheye(*k)),
    "SIMPLE_RADIAL_FISHEYE": lambda f, cx, cy, k: (f, f, cx, cy, _fisheye(k, 0, 0, 0)),
    "RADIAL_FISHEYE": lambda f, cx, cy, k1, k2: (f, f, cx, cy, _fisheye(k1, k2, 0, 0)),
}


def _model_files(directory: Path) -> list[Path]:
    return [p for n in _NAMES for p in (directory / f"{n}.bin", directory / f"{n}.txt") if p.is_file()]


def _candidates(path: Path) -> list[Path]:
    """Folders that may hold the model: `path` itself, else `path/sparse`, else each `path/sparse/*`."""
    if path.is_file():
        return [path.parent] if path.stem in _NAMES and path.suffix in (".bin", ".txt") else []
    if not path.is_dir():
        return []
    if _model_files(path):
        return [path]
    sparse = path / "sparse"
    if sparse.is_dir():
        if _model_files(sparse):
            return [sparse]
        return sorted(p for p in sparse.iterdir() if p.is_dir() and _model_files(p))
    return []


def is_colmap(path: Path) -> bool:
    """Whether `path` is a COLMAP model folder (or one of its files), or a project folder with `sparse/`."""
    return bool(_candidates(Path(path)))


def find_colmap_model(path: str | os.PathLike) -> Path:
    """The model folder for `path`, with every file pycolmap needs (cameras, images, points3D: .bin or .txt)."""
    path = Path(path)
    found = _candidates(path)
    if not found:
        raise RecordingError(f"{path}: no COLMAP model (cameras, images, points3D .bin or .txt) found")
    if len(found) > 1:
        names = ", ".join(str(p.relative_to(path)) for p in found)
        raise RecordingError(f"{path}: several COLMAP models ({names}); give the one to load")
    model = found[0]
    for ext in (".bin", ".txt"):
        if all((model / f"{n}{ext}").is_file() for n in _REQUIRED):
            return model
    have = {p.stem for p in _model_files(model)}
    missing = ", ".join(f"{n}.bin/.txt" for n in _REQUIRED if n not in have) or "a complete .bin or .txt set"
    raise RecordingError(f"{model}: incomplete COLMAP model, missing {missing}")


def _read_reconstruction(model: Path):
    try:
        import pycolmap
    except ImportError:
        raise RecordingError(
            f"{model}: reading COLMAP models needs pycolmap: pip install peeropt[colmap]"
        ) from None
    try:
        return pycolmap.Reconstruction(str(model))
    except Exception as exc:  # noqa: BLE001 - pycolmap raises ValueError or RuntimeError for unreadable files
        raise RecordingError(f"{model}: pycolmap could not read the COLMAP model ({exc})") from exc


def _lens(model: Path, camera_id: int, camera) -> Lens:
    name = camera.model.name
    label = f"camera {camera_id} ({name})"
    if name not in COLMAP_MODELS:
        raise RecordingError(
            f"{model}: {label}: camera model {name} is not supported (supported: {', '.join(COLMAP_MODELS)})"
        )
    params = [float(p) for p in camera.params]
    try:
        fx, fy, cx, cy, dist = COLMAP_MODELS[name](*params)
    except (TypeError, RecordingError) as exc:
        raise RecordingError(f"{model}: {label}: parameters {params} do not fit the model ({exc})") from None
    return Lens(fx, fy, cx - 0.5, cy - 0.5, int(camera.width), int(camera.height), dist, label)


def _images_dir(model: Path, images: str | os.PathLike | None) -> Path:
    if images is not None:
        d = Path(images)
        if not d.is_dir():
            raise RecordingError(f"{d}: image folder not found")
        return d
    for d in (model / "images", model.parent / "images", model.parent.parent / "images"):
        if d.is_dir():
            return d
    raise RecordingError(
        f"{model}: no images/ folder beside the model (COLMAP layout: project/images, project/sparse/0); "
        "pass images=... / --images DIR"
    )


def load_colmap(
    path: str | os.PathLike,
    *,
    images: str | os.PathLike | None = None,
    masks: str | os.PathLike | None = None,
    progress: bool = False,
) -> Recording:
    """Load a COLMAP sparse model (binary or text) as a `Recording` (conventions in the module docstring).

    Args:
        path: the model folder (`sparse/0`, holding cameras, images and points3D `.bin` or `.txt`), one of its
            files, or the project folder holding `sparse/` (with one model).
        images: the image folder; default: `images/` in the model folder, its parent or its grandparent.
        masks: a folder of mask files matched to the images by file name or stem (alpha: 1 keep, 0 drop).
        progress: show a progress bar while reading images.

    Raises:
        RecordingError: a missing model file, an image missing on disk, an unsupported camera model, an image
            whose size differs from its camera's, an empty model; the message names the file and the index.
    """
    model = find_colmap_model(path)
    rec = _read_reconstruction(model)
    entries = sorted(((im.name, iid, im) for iid, im in rec.images.items()), key=lambda e: e[0])
    posed = [(name, iid, im) for name, iid, im in entries if im.has_pose]
    if not posed:
        raise RecordingError(f"{model}: the COLMAP model has no registered images ({len(entries)} unposed)")
    image_dir = _images_dir(model, images)
    lenses_by_id = {}
    views, lenses = [], []
    for name, iid, im in posed:
        cid = int(im.camera_id)
        if cid not in lenses_by_id:
            lenses_by_id[cid] = _lens(model, cid, rec.cameras[cid])
        pose = im.cam_from_world()
        R_camera_world = np.asarray(pose.rotation.matrix(), np.float64)
        t_camera_world = np.asarray(pose.translation, np.float64)
        views.append(View(image_dir / name, None, R_camera_world.T, -R_camera_world.T @ t_camera_world, name,
                          f"COLMAP image id {iid}, '{name}'"))
        lenses.append(lenses_by_id[cid])
    notes = []
    if len(posed) < len(entries):
        notes.append(f"{len(entries) - len(posed)} unregistered images of the COLMAP model left out")
    pixels, alpha = read_views(views, str(model), masks_dir=None if masks is None else Path(masks),
                               progress=progress)
    return finish(views, lenses, pixels, alpha, str(model), notes)
