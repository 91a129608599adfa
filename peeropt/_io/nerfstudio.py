"""nerfstudio / instant-ngp `transforms.json`, read directly.

Conventions mapped:
- Poses: each frame's `transform_matrix` is a 4 x 4 camera -> world matrix (`T_world_camera`) in the OpenGL /
  Blender camera axes (x right, y up, z backward); peeropt's camera axes are OpenCV's (x right, y down, z
  forward): `R_world_camera = R_gl @ diag(1, -1, -1)`, the translation (the camera centre) unchanged. Lengths are
  in the file's units.
- Intrinsics: `fl_x, fl_y, cx, cy, w, h` at the top level, each overridable per frame; without `fl_x`, the
  horizontal field of view `camera_angle_x` (radians; `camera_angle_y` for `fl_y`, else `fl_y = fl_x`); without
  `cx` / `cy`, the image centre. nerfstudio puts the centre of the top-left pixel at (0.5, 0.5), peeropt at
  (0, 0): `cx = cx_file - 0.5`, `cy = cy_file - 0.5`.
- Distortion: `camera_model` "OPENCV" (default; also "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"
  as nerfstudio reads them: `k1, k2, k3, p1, p2`, OpenCV's radial-tangential model) or "OPENCV_FISHEYE"
  (`k1, k2, k3, k4`); distorted images are resampled on load to pinhole images with the same
  fx, fy, cx, cy (see `distortion`).
- Files: `file_path` (and the optional `mask_path`, alpha 1 keep / 0 drop) relative to the JSON's folder, with or
  without a leading "./" and with or without the extension.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .._errors import RecordingError
from .._geometry.cameras import check_rotation
from .distortion import Distortion
from .files import IMAGE_SUFFIXES
from .readers import NO_DISTORTION, Lens, View, finish, read_views
from .recordings import Recording, _index_dir, _number

__all__ = ["load_transforms_json", "is_transforms_json", "find_transforms_json", "TRANSFORMS_NAME"]

TRANSFORMS_NAME = "transforms.json"
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
# nerfstudio's perspective camera models: all take OpenCV's radial-tangential coefficients k1, k2, k3, p1, p2.
_PERSPECTIVE = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y", "camera_model",
               "k1", "k2", "k3", "k4", "p1", "p2")


def _read(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: not a readable JSON file ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise RecordingError(f"{path}: expected an object with a 'frames' list (nerfstudio transforms.json)")
    return doc


def find_transforms_json(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path / TRANSFORMS_NAME if path.is_dir() else path


def is_transforms_json(path: Path) -> bool:
    """Whether `path` is a JSON object with a 'frames' list, or a folder holding `transforms.json`."""
    path = Path(path)
    if path.is_dir():
        return (path / TRANSFORMS_NAME).is_file()
    if not (path.is_file() and path.suffix.lower() == ".json"):
        return False
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(doc, dict) and isinstance(doc.get("frames"), list)


def _distortion(p: dict, where: str) -> Distortion:
    model = p.get("camera_model", "OPENCV")
    k = {key: _number(p.get(key, 0.0), f"{where}: {key}") for key in ("k1", "k2", "k3", "k4", "p1", "p2")}
    if model in _PERSPECTIVE:
        if k["k4"]:
            raise RecordingError(f"{where}: k4 = {k['k4']} has no place in OpenCV's radial-tangential model")
        return Distortion("radtan", (k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]))
    if model == "OPENCV_FISHEYE":
        if k["p1"] or k["p2"]:
            raise RecordingError(f"{where}: the fisheye model has no tangential terms (p1, p2)")
        return Distortion("fisheye", (k["k1"], k["k2"], k["k3"], k["k4"]))
    raise RecordingError(f"{where}: camera_model '{model}' is not supported (supported: "
                         f"{', '.join(_PERSPECTIVE)}, OPENCV_FISHEYE)")


def _lens(p: dict, size: tuple[int, int], where: str, label: str) -> Lens:
    """The lens of a frame from its merged parameters `p`; `size` = (W, H) of the image on disk."""
    w, h = size
    if "fl_x" in p:
        fx = _number(p["fl_x"], f"{where}: fl_x")
    elif "camera_angle_x" in p:
        fx = 0.5 * w / math.tan(0.5 * _number(p["camera_angle_x"], f"{where}: camera_angle_x"))
    else:
        raise RecordingError(f"{where}: no focal length (fl_x or camera_angle_x)")
    if "fl_y" in p:
        fy = _number(p["fl_y"], f"{where}: fl_y")
    elif "camera_angle_y" in p:
        fy = 0.5 * h / math.tan(0.5 * _number(p["camera_angle_y"], f"{where}: camera_angle_y"))
    else:
        fy = fx
    cx = _number(p.get("cx", w / 2.0), f"{where}: cx") - 0.5
    cy = _number(p.get("cy", h / 2.0), f"{where}: cy") - 0.5
    declared = tuple(int(_number(p.get(k, 0), f"{where}: {k}")) for k in ("w", "h"))
    dist = _distortion(p, where)
    return Lens(fx, fy, cx, cy, *declared, NO_DISTORTION if dist.is_zero else dist,
                f"{label} ({p.get('camera_model', 'OPENCV')})")


def _pose(frame: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    """`T_world_camera` in OpenCV camera axes from the frame's OpenGL-axes camera -> world matrix."""
    if "transform_matrix" not in frame:
        raise RecordingError(f"{where}: no transform_matrix")
    m = frame["transform_matrix"]
    if not (isinstance(m, list) and len(m) in (3, 4) and all(isinstance(r, list) and len(r) == 4 for r in m)):
        raise RecordingError(f"{where}: transform_matrix must be 4 rows (or 3) of 4 numbers")
    M = np.array([[_number(v, f"{where}: transform_matrix") for v in row] for row in m])
    if M.shape == (4, 4) and np.max(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
        raise RecordingError(f"{where}: transform_matrix's last row {M[3].tolist()} is not [0, 0, 0, 1]")
    why = check_rotation(M[:3, :3])
    if why:
        raise RecordingError(f"{where}: transform_matrix is not a rigid transform: {why}")
    return M[:3, :3] @ _OPENGL_TO_OPENCV, M[:3, 3].copy()


def _file(base: Path, text, where: str, what: str, override: Path | None) -> Path:
    """A frame's file: `base / text`, else found by stem in its folder (the extension may be left out or differ);
    with `override`, looked up by name in that folder instead."""
    if not isinstance(text, str) or not text:
        raise RecordingError(f"{where}: {what} path must be a non-empty string")
    rel = Path(text)
    directory = override if override is not None else (base / rel).parent
    if not directory.is_dir():
        raise RecordingError(f"{directory}: folder of the {what} of {where} not found")
    exact = directory / rel.name
    if exact.is_file():
        return exact
    stem = rel.stem if rel.suffix.lower() in IMAGE_SUFFIXES else rel.name
    found = _index_dir(directory).get(stem.lower(), [])
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        names = ", ".join(sorted(p.name for p in found))
        raise RecordingError(f"{directory}: the {what} of {where} is ambiguous: {names}")
    raise RecordingError(f"{exact}: the {what} of {where} not found")


def load_transforms_json(
    path: str | os.PathLike,
    *,
    images: str | os.PathLike | None = None,
    masks: str | os.PathLike | None = None,
    progress: bool = False,
) -> Recording:
    """Load a nerfstudio / instant-ngp `transforms.json` as a `Recording` (conventions in the module docstring).

    Args:
        path: the JSON file, or a folder holding `transforms.json`.
        images: a folder overriding where the frames' images are looked up (by file name or stem).
        masks: a folder of mask files matched by image file name or stem; overrides the frames' `mask_path`.
        progress: show a progress bar while reading images.

    Raises:
        RecordingError: an unreadable file, a frame without its image, a non-rigid transform_matrix, an image
            whose size differs from its w, h, an unsupported camera_model; the message names the frame.
    """
    path = find_transforms_json(path)
    if not path.is_file():
        raise RecordingError(f"{path}: file not found")
    doc = _read(path)
    frames = doc["frames"]
    if not frames:
        raise RecordingError(f"{path}: the recording is empty (no frames)")
    base = path.parent
    override = None if images is None else Path(images)
    shared = {k: doc[k] for k in _INTRINSICS if k in doc}
    views, params = [], []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict) or "file_path" not in fr:
            raise RecordingError(f"{path}: frame {i}: entry needs 'file_path' and 'transform_matrix'")
        where = f"{path}: frame {i} ({fr['file_path']})"
        R, t = _pose(fr, where)
        file = _file(base, fr["file_path"], where, "image", override)
        mask = _file(base, fr["mask_path"], where, "mask", None) if "mask_path" in fr and masks is None else None
        views.append(View(file, mask, R, t, file.name, f"frame {i}"))
        own = {k: fr[k] for k in _INTRINSICS if k in fr}
        params.append((where, {**shared, **own}, f"the camera of frame {i}" if own else "the shared camera"))
    pixels, alpha = read_views(views, str(path), masks_dir=None if masks is None else Path(masks),
                               progress=progress)
    size = (pixels.shape[2], pixels.shape[1])
    lenses = [_lens(p, size, where, label) for where, p, label in params]
    return finish(views, lenses, pixels, alpha, str(path))
