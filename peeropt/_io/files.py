"""Reading and writing image files, and atomic outputs that never overwrite without `force`."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from .._errors import OutputExistsError, OutputPathError, RecordingError

__all__ = [
    "read_image",
    "write_image",
    "atomic_path",
    "atomic_dir",
    "check_writable",
    "remove_stale_temporaries",
    "IMAGE_SUFFIXES",
]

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
        raise OutputExistsError(path)


def check_writable(path: str | os.PathLike) -> Path:
    """Refuse an output `path` that cannot be written: its nearest existing folder is not a directory, or a
    file cannot be created there (a read-only folder or file system). Nothing is left behind by the check."""
    path = Path(path)
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputPathError(f"{path}: cannot be written ({parent} is not a directory)")
    try:
        fd, probe = tempfile.mkstemp(prefix=".peeropt-write-check.", dir=parent)
    except OSError as exc:
        raise OutputPathError(f"{path}: cannot be written in {parent} ({exc.strerror or exc})") from None
    os.close(fd)
    os.remove(probe)
    return path


STALE_AGE_S = 60.0  # a leftover temporary of a dead process is removed once it is at least this old


def _temp_pattern(name: str, suffix: str) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(name)}\.(?:old\.)?(\d+)\.[A-Za-z0-9_]+{re.escape(suffix)}$")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):
        return False
    except PermissionError:
        return True  # a process of another user
    return True


def remove_stale_temporaries(path: str | os.PathLike, *, directory: bool = False) -> list[Path]:
    """Remove the temporaries a killed run left beside the output `path` (see `atomic_path`); returns them."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    name, suffix = (path.name, "") if directory else (path.stem, path.suffix)
    pattern = _temp_pattern(name, suffix)
    removed = []
    now = time.time()
    for entry in path.parent.iterdir():
        match = pattern.match(entry.name)
        if not match or _pid_alive(int(match.group(1))):
            continue
        try:
            if now - entry.lstat().st_mtime < STALE_AGE_S:
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except OSError:
            continue  # removed by someone else meanwhile, or not ours to remove
        removed.append(entry)
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, force: bool = False):
    """Yield a temporary path beside `path`; on success it replaces `path` in one step.

    Refuses to start if `path` exists and not `force`; on an exception (Ctrl-C and, on the command line,
    SIGTERM included) the temporary file is removed and `path` is left as it was.

    The temporary is `.STEM.PID.RANDOM.SUFFIX` in the folder of `path` (PID: the writing process). A process
    killed outright (SIGKILL, power loss) cannot remove it; the next `atomic_path` (or `atomic_dir`) for the
    same output removes such leftovers of its own output: names of exactly that form whose PID is not a
    running process on this machine and whose modification time is at least `STALE_AGE_S` (60 s) old. Both
    conditions must hold, so that the temporaries of a live run (of this or another process) are never touched;
    other files are never touched.
    """
    path = Path(path)
    _check_new(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.{os.getpid()}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, *, force: bool = False):
    """Yield a temporary directory beside `path`; on success it becomes `path` (replacing it if `force`).

    The temporary is `.NAME.PID.RANDOM`; leftovers of killed runs are removed as in `atomic_path`.
    """
    path = Path(path)
    _check_new(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path, directory=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.{os.getpid()}.", dir=path.parent))
            os.replace(path, old / "x")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
