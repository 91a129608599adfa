"""Recordings: posed images with intrinsics and optional masks, loaded from AOS JSON or peeropt manifests.

Poses are stored in float64 as `T_world_camera` (camera -> world), OpenCV camera axes (docs/conventions.md).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import tomllib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .._errors import IndexOutOfRangeError, RecordingError
from .._geometry.cameras import Camera, Intrinsics, Pose, check_rotation
from .files import IMAGE_SUFFIXES, atomic_dir, read_image, write_image

__all__ = ["Recording", "load_recording", "save_recording", "MANIFEST_NAME"]

MANIFEST_NAME = "recording.toml"
MANIFEST_FORMAT = "peeropt-recording"
MANIFEST_VERSION = 1


@dataclasses.dataclass(frozen=True, eq=False)
class Recording:
    """Posed images of one camera path.

    The constructor takes anything numpy can read as an array for the array fields (a scalar for an
    intrinsic shared by every image), checks it and stores numpy arrays of the shapes and types below.

    Attributes:
        images: (N, H, W, C) pixels in their stored type (uint8, uint16 or float32); C = 1, 3 (RGB) or more.
        rotation: (N, 3, 3) float64, `R_world_camera`.
        translation: (N, 3) float64, `t_world_camera` (the camera centres in the world, metres).
        fx, fy, cx, cy: (N,) float64 pinhole intrinsics in pixels (equal entries when shared).
        masks: optional (N, H, W) float32 alpha in [0, 1] (1 = keep, 0 = occluder).
        names: N image names (file names or labels).
        source: where the recording came from (for messages), or None.
        notes: what loading did to the data, one sentence each (e.g. that distorted images were resampled to
            pinhole images); kept by `save_recording` in the manifest.
    """

    images: ArrayLike
    rotation: ArrayLike
    translation: ArrayLike
    fx: ArrayLike
    fy: ArrayLike
    cx: ArrayLike
    cy: ArrayLike
    masks: ArrayLike | None = None
    names: Sequence[str] = ()
    source: str | None = None
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        src = self.source or "recording"
        images = _checked_images(self.images, src)
        n = images.shape[0]
        names = tuple(self.names) if self.names else tuple(f"image {i}" for i in range(n))
        if len(names) != n:
            raise RecordingError(f"{src}: {len(names)} names for {n} images")
        _check_pixels(images, names, src)
        rot, trans = _checked_poses(self.rotation, self.translation, names, src)
        intr = _checked_intrinsics({k: getattr(self, k) for k in ("fx", "fy", "cx", "cy")}, names, src)
        masks = _checked_masks(self.masks, images.shape, names, src)
        set_ = object.__setattr__
        set_(self, "images", images)
        set_(self, "rotation", rot)
        set_(self, "translation", trans)
        for key, a in intr.items():
            set_(self, key, a)
        set_(self, "masks", masks)
        set_(self, "names", names)
        set_(self, "notes", (self.notes,) if isinstance(self.notes, str) else tuple(str(t) for t in self.notes))

    def __len__(self) -> int:
        return self.images.shape[0]

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]

    @property
    def channels(self) -> int:
        return self.images.shape[3]

    @property
    def shared_intrinsics(self) -> bool:
        return all(np.all(getattr(self, k) == getattr(self, k)[0]) for k in ("fx", "fy", "cx", "cy"))

    @property
    def value_max(self) -> float:
        """The white level of the stored type: 255, 65535, or 1.0 for float images."""
        return {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(self.images.dtype, 1.0)

    def intrinsics(self, dtype=jnp.float32) -> Intrinsics:
        """Batched (N,) intrinsics as jax arrays."""
        return Intrinsics(
            *(_on_device(getattr(self, k), dtype) for k in ("fx", "fy", "cx", "cy")), self.width, self.height
        )

    def poses(self, dtype=jnp.float32) -> Pose:
        """Batched (N,) `T_world_camera` as jax arrays."""
        return Pose(_on_device(self.rotation, dtype), _on_device(self.translation, dtype))

    def cameras(self, dtype=jnp.float32) -> Camera:
        """All N cameras as one batched `Camera`."""
        return Camera(self.intrinsics(dtype), self.poses(dtype))

    def camera(self, index: int, dtype=jnp.float32) -> Camera:
        """The camera of image `index` (negative indices count from the end)."""
        i = self._index(index)
        return Camera(self.intrinsics(dtype)[i], self.poses(dtype)[i])

    def _index(self, index: int) -> int:
        n = len(self)
        if not -n <= int(index) < n:
            raise IndexOutOfRangeError(
                f"{self.source or 'recording'}: image index {index} out of range for {n} images (0 to {n - 1})"
            )
        return int(index) % n

    def subset(self, indices: Sequence[int] | slice) -> Recording:
        """A recording of the chosen images (in that order)."""
        idx = np.arange(len(self))[indices] if isinstance(indices, slice) else np.asarray(indices, int)
        return dataclasses.replace(
            self,
            images=self.images[idx],
            rotation=self.rotation[idx],
            translation=self.translation[idx],
            fx=self.fx[idx],
            fy=self.fy[idx],
            cx=self.cx[idx],
            cy=self.cy[idx],
            masks=None if self.masks is None else self.masks[idx],
            names=tuple(self.names[i] for i in idx),
        )

    def with_poses(self, rotation, translation) -> Recording:
        """The recording with other camera poses (`R_world_camera` (N, 3, 3), `t_world_camera` (N, 3)), checked as
        the constructor checks them; the images, intrinsics, masks and names are this recording's, not copied and
        not checked again (`dataclasses.replace` re-reads every float pixel: 0.1-1 s for 300 images of 1080 x
        1080).

        Raises:
            RecordingError: poses of the wrong shape, non-finite or not rigid (naming the image)."""
        rot, trans = _checked_poses(rotation, translation, self.names, self.source or "recording")
        out = copy.copy(self)
        object.__setattr__(out, "rotation", rot)
        object.__setattr__(out, "translation", trans)
        return out

    def with_masks(self, masks: np.ndarray | None) -> Recording:
        return dataclasses.replace(self, masks=masks)

    def with_static_mask(self, mask: np.ndarray, what: str = "static mask") -> Recording:
        """The recording with one (H, W) alpha (1 keep, 0 drop) applied to every image, multiplied into its
        masks (as the AOS renderer's mask.png: a lens mount, a hood, a stamp in every frame).

        Raises:
            MaskError: the mask's size is not the images', it is not finite, or it drops every pixel.
        """
        from .masks import apply_static_mask

        return self.with_masks(apply_static_mask(self.masks, mask, len(self), (self.height, self.width), what))


def _on_device(a: ArrayLike, dtype) -> jnp.ndarray:
    """The host value `a` (an array or a number, float64 here) as a JAX array of `dtype`, converted on the host (the
    same rounding; a device conversion compiles a program of its own on a first call)."""
    return jnp.asarray(np.asarray(a, dtype))


# ------------------------------------------------------------------------------------------- validation


def _checked_images(images, src: str) -> np.ndarray:
    """Images as (N, H, W, C), N > 0, in uint8, uint16 or else float32."""
    images = np.asarray(images)
    if images.ndim == 3:
        images = images[..., None]
    if images.ndim != 4:
        raise RecordingError(f"{src}: images must be (N, H, W, C), got shape {images.shape}")
    if images.shape[0] == 0:
        raise RecordingError(f"{src}: the recording is empty (no images)")
    if images.dtype not in (np.uint8, np.uint16, np.float32):
        images = images.astype(np.float32)
    return images


def _check_pixels(images: np.ndarray, names: tuple[str, ...], src: str) -> None:
    """Float images must hold finite pixel values only."""
    if images.dtype != np.float32:
        return
    finite = np.isfinite(images.reshape(images.shape[0], -1)).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise RecordingError(f"{src}: image {bad} ({names[bad]}) has non-finite pixel values")


def _checked_poses(rotation, translation, names: tuple[str, ...], src: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3, 3) rotations and (N, 3) translations in float64, each pose finite and rigid."""
    n = len(names)
    rot = np.asarray(rotation, np.float64)
    trans = np.asarray(translation, np.float64)
    if rot.shape != (n, 3, 3) or trans.shape != (n, 3):
        raise RecordingError(
            f"{src}: {n} images but poses of shapes {rot.shape} and {trans.shape} "
            f"(expected ({n}, 3, 3) and ({n}, 3))"
        )
    for i in range(n):
        if not np.all(np.isfinite(trans[i])):
            raise RecordingError(f"{src}: pose {i} ({names[i]}) has a non-finite translation {trans[i]}")
        why = check_rotation(rot[i])
        if why:
            raise RecordingError(f"{src}: pose {i} ({names[i]}) is not a rigid transform: {why}")
    return rot, trans


def _checked_intrinsics(values: dict, names: tuple[str, ...], src: str) -> dict[str, np.ndarray]:
    """fx, fy, cx, cy (pixels) broadcast to (N,) float64 copies, finite, with positive focal lengths."""
    n = len(names)
    intr = {}
    for key, value in values.items():
        a = np.broadcast_to(np.asarray(value, np.float64), (n,)).copy()
        if not np.all(np.isfinite(a)):
            i = int(np.flatnonzero(~np.isfinite(a))[0])
            raise RecordingError(f"{src}: image {i} ({names[i]}) has a non-finite intrinsic {key}")
        intr[key] = a
    for key in ("fx", "fy"):
        if np.any(intr[key] <= 0):
            i = int(np.flatnonzero(intr[key] <= 0)[0])
            raise RecordingError(f"{src}: image {i} ({names[i]}) has a non-positive focal length {key}")
    return intr


def _checked_masks(masks, image_shape: tuple[int, ...], names: tuple[str, ...], src: str) -> np.ndarray | None:
    """Masks as (N, H, W) float32 in [0, 1] matching images of `image_shape` (N, H, W, C), or None."""
    if masks is None:
        return None
    masks = np.asarray(masks, np.float32)
    if masks.ndim == 4 and masks.shape[-1] == 1:
        masks = masks[..., 0]
    if masks.shape != image_shape[:3]:
        raise RecordingError(f"{src}: masks of shape {masks.shape} for images of shape {image_shape}")
    bad = ~np.isfinite(masks) | (masks < 0) | (masks > 1)
    if bad.any():
        i = int(np.flatnonzero(bad.reshape(len(names), -1).any(axis=1))[0])
        raise RecordingError(f"{src}: mask {i} ({names[i]}) has values outside [0, 1] or non-finite")
    return masks


# ----------------------------------------------------------------------------------------------- loading


def load_recording(
    path: str | os.PathLike,
    *,
    fov_deg: float | None = None,
    poses: str | os.PathLike | None = None,
    images: str | os.PathLike | None = None,
    masks: str | os.PathLike | None = None,
    progress: bool = False,
    **options,
) -> Recording:
    """Load a recording, recognising its format from `path`.

    `path` is one of (docs/own_recording.md shows each):
    - a peeropt manifest (`recording.toml`) or a directory holding one;
    - an AOS poses JSON file, or a directory holding `poses.json` (or one JSON file under `poses/`) beside an
      `images/` folder;
    - a COLMAP sparse model folder (`sparse/0`, binary or text; needs the `colmap` extra) or a COLMAP project
      folder holding `sparse/`, with the images in `images/` beside it (`peeropt._io.colmap.load_colmap`);
    - a nerfstudio / instant-ngp `transforms.json`, or a directory holding one
      (`peeropt._io.nerfstudio.load_transforms_json`);
    - any other format listed in `peeropt._io.sources.SOURCES`.
    Distorted images (COLMAP, nerfstudio) are resampled to pinhole images on load; `Recording.notes` says so.

    Args:
        path: the recording.
        fov_deg: horizontal field of view in degrees for formats without intrinsics (AOS): a square-pixel
            pinhole camera centred on the image. Ignored for formats that carry intrinsics.
        poses: an AOS poses file overriding the one found at `path` (the recording is then AOS).
        images: the image folder overriding the one found at `path`.
        masks: a folder of mask files matched to images by file stem (8-bit PNG = value / 255, 16-bit PNG =
            value / 65535, float32 TIFF / .npy = as is in [0, 1]); overrides masks named in the recording.
        progress: show a progress bar while reading images.
        **options: options of a format's reader (see `SOURCES`); AOS and manifests take none.

    Raises:
        RecordingError: naming the file, the image index and the problem.
    """
    path = Path(path)
    if not path.exists() and poses is None:
        raise RecordingError(f"{path}: no such file or directory")
    if poses is None and not _is_manifest(path):
        from .sources import find_source, load_source

        source = find_source(path)
        if source is not None:
            return load_source(source, path, images=images, masks=masks, progress=progress, **options)
    if options:
        raise RecordingError(f"{path}: options {', '.join(sorted(options))} do not apply to AOS recordings or "
                             "manifests")
    manifest = None
    if poses is not None:
        poses_file = Path(poses)
    elif path.is_file() and path.suffix.lower() == ".toml":
        manifest = path
    elif path.is_file():
        poses_file = path
    elif (path / MANIFEST_NAME).is_file():
        manifest = path / MANIFEST_NAME
    else:
        poses_file = _find_poses_json(path)
    if manifest is not None:
        rec = _load_manifest(manifest, images_dir=images, progress=progress)
    else:
        if images is not None:
            images_dir = Path(images)
        else:
            images_dir = _find_images_dir(path if path.is_dir() else poses_file.parent, poses_file)
        rec = _load_aos(poses_file, images_dir, fov_deg, progress=progress)
    if masks is not None:
        rec = rec.with_masks(_load_masks_dir(Path(masks), rec))
    return rec


def _is_manifest(path: Path) -> bool:
    return path.suffix.lower() == ".toml" if path.is_file() else (path / MANIFEST_NAME).is_file()


def _find_poses_json(directory: Path) -> Path:
    if (directory / "poses.json").is_file():
        return directory / "poses.json"
    sub = directory / "poses"
    if sub.is_dir():
        if (sub / "poses.json").is_file():
            return sub / "poses.json"
        found = sorted(sub.glob("*.json"))
        if len(found) == 1:
            return found[0]
        if len(found) > 1:
            names = ", ".join(p.name for p in found)
            raise RecordingError(f"{sub}: several pose files ({names}); choose one with poses=... / --poses")
    raise RecordingError(
        f"{directory}: no {MANIFEST_NAME}, poses.json or poses/*.json found (nor a COLMAP model or a "
        "transforms.json); pass poses=... / --poses"
    )


def _find_images_dir(directory: Path, poses_file: Path) -> Path:
    candidates = [directory / "images", poses_file.parent / "images", poses_file.parent.parent / "images"]
    for c in candidates:
        if c.is_dir():
            return c
    # A single images* folder (e.g. images_ldr/) beside the poses or one level up.
    for base in (directory, poses_file.parent.parent):
        found = sorted(p for p in base.glob("images*") if p.is_dir())
        if len(found) == 1:
            return found[0]
    raise RecordingError(f"{directory}: no images/ folder found for {poses_file}; pass images=... / --images")


def _index_dir(directory: Path) -> dict[str, list[Path]]:
    """Map lower-case file stems to image files in a directory."""
    if not directory.is_dir():
        raise RecordingError(f"{directory}: image folder not found")
    table: dict[str, list[Path]] = {}
    for p in directory.iterdir():
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
            table.setdefault(p.stem.lower(), []).append(p)
    return table


def _resolve(directory: Path, name: str, table: dict[str, list[Path]], what: str) -> Path:
    """Find `name` in `directory`: exactly, else by stem when the extension or its case differs on disk."""
    exact = directory / name
    if exact.is_file():
        return exact
    stem = Path(name).stem.lower()
    found = table.get(stem, [])
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        raise RecordingError(
            f"{directory}: {what} '{name}' is ambiguous: {', '.join(sorted(p.name for p in found))}"
        )
    raise RecordingError(f"{directory}: {what} '{name}' not found (no file with stem '{Path(name).stem}')")


def _read_all(files: Sequence[Path], progress: bool, desc: str) -> list[np.ndarray]:
    def read(p):
        return read_image(p)

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 2)) as pool:
        it = pool.map(read, files)
        if progress and len(files) > 1:
            from tqdm import tqdm

            it = tqdm(it, total=len(files), desc=desc, unit="img")
        return list(it)


def _stack_images(arrays: list[np.ndarray], files: Sequence[Path], source: str) -> np.ndarray:
    first = arrays[0]
    for i, a in enumerate(arrays):
        if a.shape != first.shape:
            raise RecordingError(
                f"{files[i]}: image {i} has size {a.shape[1]}x{a.shape[0]} with {a.shape[2]} channel(s), "
                f"but image 0 ({files[0].name}) has {first.shape[1]}x{first.shape[0]} with {first.shape[2]}"
            )
        if a.dtype != first.dtype:
            raise RecordingError(
                f"{files[i]}: image {i} is {a.dtype} but image 0 ({files[0].name}) is {first.dtype}"
            )
    return np.stack(arrays)


def _number(value, where: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise RecordingError(f"{where}: '{value}' is not a number") from None
    if not math.isfinite(x):
        raise RecordingError(f"{where}: non-finite number {value}")
    return x


def _load_aos(poses_file: Path, images_dir: Path, fov_deg: float | None, *, progress: bool) -> Recording:
    if not poses_file.is_file():
        raise RecordingError(f"{poses_file}: poses file not found")
    try:
        doc = json.loads(poses_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{poses_file}: not a readable JSON file ({exc})") from exc
    entries = doc.get("images") if isinstance(doc, dict) else None
    if not isinstance(entries, list):
        raise RecordingError(f"{poses_file}: expected an object with an 'images' list (AOS format)")
    if not entries:
        raise RecordingError(f"{poses_file}: the recording is empty (no entries in 'images')")
    if fov_deg is None:
        raise RecordingError(
            f"{poses_file}: AOS poses carry no intrinsics; give the field of view (fov_deg=... / --fov DEG)"
        )
    table = _index_dir(images_dir)
    files, rots, trans, names = [], [], [], []
    for i, e in enumerate(entries):
        where = f"{poses_file}: image {i}"
        if not isinstance(e, dict) or "imagefile" not in e or "M3x4" not in e:
            raise RecordingError(f"{where}: entry needs 'imagefile' and 'M3x4'")
        m = e["M3x4"]
        if not (isinstance(m, list) and len(m) == 3 and all(isinstance(r, list) and len(r) == 4 for r in m)):
            raise RecordingError(f"{where} ({e['imagefile']}): M3x4 must be 3 rows of 4 numbers")
        M = np.array([[_number(v, f"{where} ({e['imagefile']}) M3x4") for v in row] for row in m])
        R_camera_world, t_camera_world = M[:, :3], M[:, 3]
        why = check_rotation(R_camera_world)
        if why:
            raise RecordingError(f"{where} ({e['imagefile']}): M3x4 is not a rigid transform: {why}")
        # AOS stores world -> camera; peeropt keeps camera -> world.
        rots.append(R_camera_world.T)
        trans.append(-R_camera_world.T @ t_camera_world)
        files.append(_resolve(images_dir, str(e["imagefile"]), table, f"image {i}"))
        names.append(str(e["imagefile"]))
    arrays = _read_all(files, progress, "reading images")
    images = _stack_images(arrays, files, str(poses_file))
    h, w = images.shape[1:3]
    if not (0.0 < float(fov_deg) < 180.0):
        raise RecordingError(f"{poses_file}: field of view {fov_deg} degrees is not in (0, 180)")
    f = (w / 2.0) / math.tan(math.radians(float(fov_deg)) / 2.0)
    return Recording(
        images=images,
        rotation=np.stack(rots),
        translation=np.stack(trans),
        fx=np.full(len(files), f),
        fy=np.full(len(files), f),
        cx=np.full(len(files), (w - 1) / 2.0),
        cy=np.full(len(files), (h - 1) / 2.0),
        names=tuple(names),
        source=str(poses_file),
    )


def read_mask(path: Path) -> np.ndarray:
    """Read a mask file as float32 alpha (H, W) in [0, 1], by the value range of its type."""
    m = read_image(path)
    if m.shape[2] != 1:
        raise RecordingError(f"{path}: a mask must have one channel, found {m.shape[2]}")
    m = m[..., 0]
    if m.dtype == np.uint8:
        return m.astype(np.float32) / 255.0
    if m.dtype == np.uint16:
        return m.astype(np.float32) / 65535.0
    if not np.all(np.isfinite(m)) or m.min() < 0.0 or m.max() > 1.0:
        raise RecordingError(f"{path}: float mask values must lie in [0, 1] (found {m.min()} to {m.max()})")
    return m.astype(np.float32)


def _load_masks(files: Sequence[Path], rec_shape: tuple[int, int], progress: bool) -> np.ndarray:
    def read(p):
        return read_mask(p)

    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 2)) as pool:
        out = list(pool.map(read, files))
    for i, (p, m) in enumerate(zip(files, out, strict=True)):
        if m.shape != rec_shape:
            raise RecordingError(
                f"{p}: mask {i} is {m.shape[1]}x{m.shape[0]} but the images are {rec_shape[1]}x{rec_shape[0]}"
            )
    return np.stack(out)


def _load_masks_dir(directory: Path, rec: Recording) -> np.ndarray:
    table = _index_dir(directory)
    files = [_resolve(directory, Path(n).name, table, f"mask for image {i}") for i, n in enumerate(rec.names)]
    return _load_masks(files, (rec.height, rec.width), progress=False)


# ---------------------------------------------------------------------------------------------- manifest


_UNITS = {"metres": 1.0, "meters": 1.0, "m": 1.0, "millimetres": 1e-3, "mm": 1e-3, "centimetres": 1e-2}
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes (y up, z backward) -> OpenCV.


class _Frame(NamedTuple):
    """How a manifest writes poses: metres per length unit, pose direction and camera axes."""

    scale: float
    direction: str  # "T_world_camera" or "T_camera_world"
    axes: str  # "opencv" or "opengl"


class _Entry(NamedTuple):
    """One [[images]] entry of a manifest, its pose as OpenCV `T_world_camera` in metres."""

    file: Path
    mask: Path | None
    rotation: np.ndarray
    translation: np.ndarray
    name: str
    intrinsics: list[float]  # fx, fy, cx, cy in pixels
    size: tuple[int, int]  # (width, height) the intrinsics were given for; (0, 0) when not given


def _load_manifest(manifest: Path, *, images_dir=None, progress: bool) -> Recording:
    doc = _read_manifest(manifest)
    frame = _manifest_frame(manifest, doc.get("recording", {}))
    entries = doc.get("images", [])
    if not entries:
        raise RecordingError(f"{manifest}: the recording is empty (no [[images]] entries)")
    idir = Path(images_dir) if images_dir is not None else manifest.parent
    table = _index_dir(idir) if images_dir is not None else None
    shared = doc.get("intrinsics")
    parsed = [_manifest_entry(manifest, i, e, frame, shared, idir, table) for i, e in enumerate(entries)]
    mask_files = [p.mask for p in parsed if p.mask is not None]
    if mask_files and len(mask_files) != len(entries):
        raise RecordingError(f"{manifest}: {len(mask_files)} masks for {len(entries)} images (give all or none)")
    files = [p.file for p in parsed]
    for i, p in enumerate(files):
        if not p.is_file():
            raise RecordingError(f"{p}: image {i} named in {manifest} not found")
    arrays = _read_all(files, progress, "reading images")
    images = _stack_images(arrays, files, str(manifest))
    _check_sizes(files, [p.size for p in parsed], images)
    masks = _load_masks(mask_files, images.shape[1:3], progress) if mask_files else None
    K = np.array([p.intrinsics for p in parsed])
    return Recording(
        images=images,
        rotation=np.stack([p.rotation for p in parsed]),
        translation=np.stack([p.translation for p in parsed]),
        fx=K[:, 0],
        fy=K[:, 1],
        cx=K[:, 2],
        cy=K[:, 3],
        masks=masks,
        names=tuple(p.name for p in parsed),
        source=str(manifest),
        notes=tuple(doc["recording"].get("notes", ())),
    )


def _read_manifest(manifest: Path) -> dict:
    try:
        return tomllib.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RecordingError(f"{manifest}: not a readable TOML manifest ({exc})") from exc


def _manifest_frame(manifest: Path, head: dict) -> _Frame:
    """Check the [recording] table (format, version) and read its units, pose direction and camera axes."""
    if head.get("format") != MANIFEST_FORMAT:
        raise RecordingError(f"{manifest}: [recording] format must be '{MANIFEST_FORMAT}'")
    if int(head.get("version", 0)) != MANIFEST_VERSION:
        raise RecordingError(f"{manifest}: unsupported manifest version {head.get('version')}")
    units = head.get("units", "metres")
    scale = _UNITS.get(units)
    if scale is None:
        raise RecordingError(f"{manifest}: unknown length units '{units}'")
    direction = head.get("pose", "T_world_camera")
    if direction not in ("T_world_camera", "T_camera_world"):
        raise RecordingError(f"{manifest}: pose must be 'T_world_camera' or 'T_camera_world', not '{direction}'")
    axes = head.get("camera_axes", "opencv")
    if axes not in ("opencv", "opengl"):
        raise RecordingError(f"{manifest}: camera_axes must be 'opencv' or 'opengl', not '{axes}'")
    return _Frame(scale, direction, axes)


def _manifest_entry(manifest: Path, i: int, e: dict, frame: _Frame, shared: dict | None, idir: Path,
                    table: dict[str, list[Path]] | None) -> _Entry:
    """Parse entry `i`; its image is `idir / file` as written (`table` None), else found in `idir` by name."""
    where = f"{manifest}: image {i}"
    if "file" not in e:
        raise RecordingError(f"{where}: entry has no 'file'")
    where = f"{where} ({e['file']})"
    R, t = _entry_pose(e, where, frame)
    kk, size = _entry_intrinsics(e.get("intrinsics", shared), where)
    if table is None:
        file = idir / e["file"]
    else:
        file = _resolve(idir, Path(e["file"]).name, table, f"image {i}")
    mask = manifest.parent / e["mask"] if "mask" in e else None
    return _Entry(file, mask, R, t, str(e.get("name", e["file"])), kk, size)


def _entry_pose(e: dict, where: str, frame: _Frame) -> tuple[np.ndarray, np.ndarray]:
    """An entry's rigid pose as OpenCV `T_world_camera`: (3, 3) rotation and (3,) translation in metres."""
    try:
        R = np.array([[_number(v, f"{where} rotation") for v in row] for row in e["rotation"]])
        t = np.array([_number(v, f"{where} translation") for v in e["translation"]]) * frame.scale
    except KeyError as exc:
        raise RecordingError(f"{where}: missing {exc.args[0]}") from None
    if R.shape != (3, 3) or t.shape != (3,):
        raise RecordingError(f"{where}: rotation must be 3x3 and translation 3 numbers")
    why = check_rotation(R)
    if why:
        raise RecordingError(f"{where}: pose is not a rigid transform: {why}")
    if frame.direction == "T_camera_world":
        R, t = R.T, -R.T @ t
    if frame.axes == "opengl":
        R = R @ _OPENGL_TO_OPENCV
    return R, t


def _entry_intrinsics(table: dict | None, where: str) -> tuple[list[float], tuple[int, int]]:
    """[fx, fy, cx, cy] in pixels and the (width, height) they were given for ((0, 0) when not given)."""
    if table is None:
        raise RecordingError(f"{where}: no intrinsics (give [intrinsics] or per-image intrinsics)")
    dist = table.get("distortion", [])
    if dist and any(float(d) != 0.0 for d in dist):
        raise RecordingError(f"{where}: lens distortion {dist} is not supported yet; undistort the images")
    return [_number(table.get(k), f"{where} intrinsics {k}") for k in ("fx", "fy", "cx", "cy")], (
        int(table.get("width", 0)),
        int(table.get("height", 0)),
    )


def _check_sizes(files: Sequence[Path], sizes: Sequence[tuple[int, int]], images: np.ndarray) -> None:
    """Each image must have the size its intrinsics were given for (where given)."""
    for i, (w, h) in enumerate(sizes):
        if (w, h) != (images.shape[2], images.shape[1]) and (w, h) != (0, 0):
            raise RecordingError(
                f"{files[i]}: image {i} is {images.shape[2]}x{images.shape[1]} but its intrinsics say {w}x{h}"
            )


def _image_suffix(images: np.ndarray) -> str:
    if images.shape[3] in (1, 3) and images.dtype in (np.uint8, np.uint16):
        return ".png"
    if images.shape[3] in (1, 3) and images.dtype == np.float32:
        return ".tiff"
    return ".npy"


def save_recording(
    recording: Recording, directory: str | os.PathLike, *, force: bool = False, extra: dict | None = None
) -> Path:
    """Write `recording` as a peeropt manifest directory: `recording.toml`, `images/`, `masks/`.

    Pixels are written losslessly (PNG for 8/16-bit grey or RGB, TIFF for float grey or RGB, .npy for other
    band counts); masks as float32 TIFF. Poses are written as `T_world_camera` in metres with full float64
    precision, so `load_recording(save_recording(r, d))` reproduces `r` exactly.

    The directory is written atomically and an existing one is kept unless `force`.
    `extra` adds tables to the manifest (e.g. `{"scene": {...}}`); it must not use reserved keys.

    Returns:
        The path of the manifest.
    """
    import tomli_w

    directory = Path(directory)
    rec = recording
    suffix = _image_suffix(rec.images)
    width = len(str(len(rec) - 1))
    doc: dict = {
        "recording": {
            "format": MANIFEST_FORMAT,
            "version": MANIFEST_VERSION,
            "units": "metres",
            "pose": "T_world_camera",
            "camera_axes": "opencv",
            "pixel_centres": "pixel (0, 0) is centred at (u, v) = (0, 0)",
            "mask_values": "alpha in [0, 1]: 1 keeps a pixel, 0 drops it (occluder)",
        }
    }
    if rec.notes:
        doc["recording"]["notes"] = list(rec.notes)
    shared = rec.shared_intrinsics
    if shared:
        doc["intrinsics"] = _intr_table(rec, 0)
    entries = []
    for i in range(len(rec)):
        stem = f"{i:0{width}d}"
        e = {
            "file": f"images/{stem}{suffix}",
            "name": rec.names[i],
            "rotation": [[float(v) for v in row] for row in rec.rotation[i]],
            "translation": [float(v) for v in rec.translation[i]],
        }
        if rec.masks is not None:
            e["mask"] = f"masks/{stem}.tiff"
        if not shared:
            e["intrinsics"] = _intr_table(rec, i)
        entries.append(e)
    doc["images"] = entries
    if extra:
        for k in extra:
            if k in doc:
                raise ValueError(f"extra manifest table '{k}' clashes with a reserved key")
        doc.update(extra)
    with atomic_dir(directory, force=force) as tmp:
        (tmp / "images").mkdir()
        for i, e in enumerate(entries):
            write_image(tmp / e["file"], rec.images[i])
        if rec.masks is not None:
            (tmp / "masks").mkdir()
            for i, e in enumerate(entries):
                write_image(tmp / e["mask"], rec.masks[i].astype(np.float32))
        (tmp / MANIFEST_NAME).write_text(tomli_w.dumps(doc))
    return directory / MANIFEST_NAME


def _intr_table(rec: Recording, i: int) -> dict:
    return {
        "width": rec.width,
        "height": rec.height,
        "fx": float(rec.fx[i]),
        "fy": float(rec.fy[i]),
        "cx": float(rec.cx[i]),
        "cy": float(rec.cy[i]),
        "distortion": [],
    }
