"""Camera motions read from files: poses relative to the centre camera in JSON or TOML (`load_motion_file`)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .._errors import SceneError
from .._geometry.cameras import Pose, rotation_xyz
from .._geometry.motions import Motion

__all__ = ["load_motion_file"]


def load_motion_file(path: str | os.PathLike) -> Motion:
    """Read camera poses relative to the centre camera from a JSON or TOML file.

    Format (`T_start_camera`: camera i -> centre camera frame, OpenCV axes, metres), one of:
      - a list of offsets `[[x, y], ...]` or `[[x, y, z], ...]` (orientation fixed), top level (JSON) or under
        the key `offsets_m`;
      - `poses`: a list of tables with `translation_m` [x, y, z] and optionally `rotation` (3 x 3 rows) or
        `rotation_deg` [rx, ry, rz] (R = Rz Ry Rx, degrees);
    and optionally `frame_rate` (Hz, default 30) for the sample times.
    """
    path = Path(path)
    try:
        text = path.read_text()
        if path.suffix.lower() == ".toml":
            import tomllib

            doc = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise SceneError(f"{path}: not a readable motion file ({exc})") from exc
    if isinstance(doc, list):
        doc = {"offsets_m": doc}
    if not isinstance(doc, dict) or not ({"offsets_m", "poses"} & set(doc)):
        raise SceneError(f"{path}: expected a list of offsets, or a table with 'offsets_m' or 'poses'")
    rots, trans = [], []
    if "offsets_m" in doc:
        for i, o in enumerate(doc["offsets_m"]):
            v = _numbers(o, f"{path}: offsets_m[{i}]")
            if len(v) not in (2, 3):
                raise SceneError(f"{path}: offsets_m[{i}] must have 2 or 3 numbers, got {len(v)}")
            trans.append(np.array(list(v) + [0.0] * (3 - len(v))))
            rots.append(np.eye(3))
    else:
        for i, p in enumerate(doc["poses"]):
            where = f"{path}: poses[{i}]"
            if not isinstance(p, dict) or "translation_m" not in p:
                raise SceneError(f"{where}: needs 'translation_m'")
            tr = np.array(_numbers(p["translation_m"], f"{where}.translation_m"))
            if tr.shape != (3,):
                raise SceneError(f"{where}: translation_m must have 3 numbers")
            if "rotation" in p:
                rot = np.array([_numbers(r, f"{where}.rotation") for r in p["rotation"]])
            elif "rotation_deg" in p:
                a = np.radians(_numbers(p["rotation_deg"], f"{where}.rotation_deg"))
                if a.shape != (3,):
                    raise SceneError(f"{where}: rotation_deg must have 3 numbers")
                rot = np.asarray(rotation_xyz(*a), np.float64)
            else:
                rot = np.eye(3)
            from .._geometry.cameras import check_rotation

            why = check_rotation(rot)
            if why:
                raise SceneError(f"{where}: {why}")
            rots.append(rot)
            trans.append(tr)
    if not trans:
        raise SceneError(f"{path}: the motion has no poses")
    n = len(trans)
    rate = float(doc.get("frame_rate", 30.0))
    times = jnp.asarray(np.arange(n) / rate, jnp.float32)
    trans_a = np.stack(trans)
    pose = Pose(jnp.asarray(np.stack(rots), jnp.float32), jnp.asarray(trans_a, jnp.float32))
    return Motion("file", times, pose, jnp.asarray(trans_a[:, :2], jnp.float32))


def _numbers(v, where):
    if not isinstance(v, list | tuple) or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                                  and math.isfinite(x) for x in v):
        raise SceneError(f"{where}: expected a list of finite numbers, got {v!r}")
    return np.asarray(v, np.float64)
