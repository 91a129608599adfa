"""Reading and writing image files, and atomic outputs that never overwrite without `force`."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from .._errors import OutputExistsError, RecordingError

__all__ = ["read_image", "write_image", "atomic_path", "atomic_dir", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".exr", ".npy")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image as (H, W, C) in its stored dtype; colour channels in RGB order (a 4th band is kept).

    `.npy` files hold (H, W) or (H, W, C) arrays of any number of bands.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: file not found")
    if path.suffix.lower() == ".npy":
        try:
            img = np.load(path, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - report any decoder failure with the file name
            raise RecordingError(f"{path}: unreadable array file ({exc})") from exc
    else:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RecordingError(f"{path}: unreadable image (not a format OpenCV can decode, or corrupt)")
        if img.ndim == 3 and img.shape[2] >= 3:
            img = np.concatenate([img[..., 2::-1], img[..., 3:]], axis=-1)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        raise RecordingError(f"{path}: expected an (H, W) or (H, W, C) image, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        raise RecordingError(f"{path}: unsupported pixel type {img.dtype} (use 8/16-bit or float)")
    if img.dtype == np.float64:
        img = img.astype(np.float32)
    return np.ascontiguousarray(img)


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write (H, W) or (H, W, C) pixels as they are (RGB order in the array) to PNG/TIFF/NPY by suffix."""
    path = Path(path)
    image = np.asarray(image)
    if path.suffix.lower() == ".npy":
        with open(path, "wb") as f:
            np.save(f, image, allow_pickle=False)
        return
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[2] >= 3:
        image = np.concatenate([image[..., 2::-1], image[..., 3:]], axis=-1)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: OpenCV could not write an image of shape {image.shape} and type {image.dtype}")


def _check_new(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists already: pass force=True (--force) to overwrite it")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, force: bool = False):
    """Yield a temporary path beside `path`; on success it replaces `path` in one step.

    Refuses to start if `path` exists and not `force`; on an exception the temporary file is removed and
    `path` is left as it was.
    """
    path = Path(path)
    _check_new(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, force: bool = False):
    """Yield a temporary directory beside `path`; on success it becomes `path` (replacing it if `force`)."""
    path = Path(path)
    _check_new(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
            os.replace(path, old / "x")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
