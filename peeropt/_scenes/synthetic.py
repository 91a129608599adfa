"""A minimal analytic scene: a textured plane behind an optional occluder plane, seen from posed cameras.

Rendered in float64 numpy by exact ray casting (no sampling error at pixel centres), so it serves as ground
truth for the integrator's tests and as the small recording the demo makes when no data is given. The full
procedural scenes live in `_scenes` / `_render`.

World frame = the centre camera's frame (OpenCV axes): the target plane is Z = `distance`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .._io.recordings import Recording

__all__ = ["smooth_texture", "random_texture", "bars_occluder", "render_plane", "plane_recording"]


def smooth_texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A band-limited texture on the plane (metres in, values in about [0.15, 0.85]): long sinusoids (periods of
    2.4-3.9 m, some 60 pixels or more at the default test distance) so bilinear sampling is accurate to ~1e-4."""
    return (0.5 + 0.15 * np.sin(2 * math.pi * x / 2.7 + 0.3) * np.cos(2 * math.pi * y / 3.9)
            + 0.1 * np.sin(2 * math.pi * (x + 0.7 * y) / 3.3) + 0.1 * np.cos(2 * math.pi * (0.4 * x - y) / 2.4))


def random_texture(seed: int = 0, *, cell: float = 0.02) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A piecewise-constant random texture (cells of `cell` metres): sharp edges everywhere."""
    rng = np.random.default_rng(seed)
    table = rng.uniform(0.05, 0.95, size=(1024, 1024))

    def tex(x, y):
        i = np.floor(x / cell).astype(np.int64) % 1024
        j = np.floor(y / cell).astype(np.int64) % 1024
        return table[j, i]

    return tex


def bars_occluder(width: float = 0.03, spacing: float = 0.1, angle_deg: float = 90.0):
    """Opaque bars (width, spacing in metres) at an angle (90 = vertical bars): returns a coverage function."""
    a = math.radians(angle_deg)
    nx, ny = math.sin(a), -math.cos(a)

    def covers(x, y):
        s = (x * nx + y * ny) / spacing
        return (s - np.floor(s)) * spacing < width

    return covers


def render_plane(
    R_world_camera: np.ndarray,
    t_world_camera: np.ndarray,
    f: float,
    width: int,
    height: int,
    distance: float,
    texture: Callable = smooth_texture,
    occluder: tuple[float, Callable, float] | None = None,
    cx: float | None = None,
    cy: float | None = None,
    fy: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one camera: (image (H, W) float64, occluded (H, W) bool).

    `occluder` = (depth Z, coverage function of (X, Y), occluder value).
    """
    cx = (width - 1) / 2 if cx is None else cx
    cy = (height - 1) / 2 if cy is None else cy
    fy = f if fy is None else fy
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d_cam = np.stack([(uu - cx) / f, (vv - cy) / fy, np.ones_like(uu)], -1)
    d = d_cam @ np.asarray(R_world_camera, np.float64).T
    o = np.asarray(t_world_camera, np.float64)
    t = (distance - o[2]) / d[..., 2]
    X = o + d * t[..., None]
    img = texture(X[..., 0], X[..., 1])
    occ = np.zeros(img.shape, bool)
    if occluder is not None:
        z_o, covers, value = occluder
        t_o = (z_o - o[2]) / d[..., 2]
        Xo = o + d * t_o[..., None]
        occ = (t_o > 0) & covers(Xo[..., 0], Xo[..., 1])
        img = np.where(occ, value, img)
    return img, occ


def plane_recording(
    *,
    width: int = 96,
    height: int = 64,
    samples: int = 9,
    aperture: float = 0.2,
    distance: float = 4.0,
    fov_deg: float = 50.0,
    texture: Callable = smooth_texture,
    occluder: tuple[float, Callable, float] | None = None,
    rotate_deg: float = 0.0,
    vertical: bool = False,
    dtype=np.float32,
) -> tuple[Recording, np.ndarray]:
    """A recording of `samples` cameras on a horizontal (or vertical) line of length `aperture` at Z = 0.

    With `rotate_deg`, each camera is also turned (about its y axis, then x) by up to that angle, so the
    warps are general homographies. Returns (recording, occluded masks (N, H, W) bool).
    """
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    offsets = np.linspace(-aperture / 2, aperture / 2, samples)
    imgs, occs, Rs, ts = [], [], [], []
    for k, s in enumerate(offsets):
        t = np.array([0.0, s, 0.0]) if vertical else np.array([s, 0.0, 0.0])
        if rotate_deg:
            frac = (k - (samples - 1) / 2) / max((samples - 1) / 2, 1)
            ay, ax = math.radians(rotate_deg * frac), math.radians(0.5 * rotate_deg * frac)
            Ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
            Rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
            R = Ry @ Rx
        else:
            R = np.eye(3)
        img, occ = render_plane(R, t, f, width, height, distance, texture, occluder)
        imgs.append(img)
        occs.append(occ)
        Rs.append(R)
        ts.append(t)
    images = np.stack(imgs)[..., None]
    if np.dtype(dtype) == np.uint8:
        images = np.clip(np.round(images * 255), 0, 255).astype(np.uint8)
    else:
        images = images.astype(dtype)
    rec = Recording(
        images=images,
        rotation=np.stack(Rs),
        translation=np.stack(ts),
        fx=np.full(samples, f),
        fy=np.full(samples, f),
        cx=np.full(samples, (width - 1) / 2),
        cy=np.full(samples, (height - 1) / 2),
        names=tuple(f"cam{k:02d}" for k in range(samples)),
        source="synthetic plane",
    )
    return rec, np.stack(occs)
