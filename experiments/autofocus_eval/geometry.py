"""Exact ray / plane geometry of the evaluation scenes (numpy, float64 scalars, float32 pixel grids).

Frames: everything is built in the reference camera's frame (OpenCV axes: x right, y down, z forward), the
camera of image N // 2, which is peeropt's default view. All cameras of a scene are parallel (the rotation from
each camera to the reference frame is the identity) and their centres lie in the reference frame's x-y plane.
The recording's world frame is that frame moved by a random rigid `T_world_ref`, so a generator bug that mixes
frames shows up as a wrong projection.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["LAYOUTS", "Plane", "camera_offsets", "max_baseline", "pixel_rays", "random_rotation", "tilt_rotation"]

LAYOUTS = ("line", "diagonal", "grid", "circle")


def camera_offsets(layout: str, n: int, aperture: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) camera centres in the reference frame (z = 0) of `layout`, scaled so that the largest distance
    between two centres is `aperture` (m), and shifted so that centre n // 2 is the origin."""
    if layout == "line":
        xy = np.stack([np.linspace(-0.5, 0.5, n), np.zeros(n)], -1)
    elif layout == "diagonal":
        a = rng.choice([math.pi / 4, -math.pi / 4]) + rng.uniform(-0.2, 0.2)
        t = np.linspace(-0.5, 0.5, n)
        xy = np.stack([t * math.cos(a), t * math.sin(a)], -1)
    elif layout == "grid":
        rows = int(math.isqrt(n))
        while n % rows:
            rows -= 1
        cols = n // rows
        yy, xx = np.meshgrid(np.linspace(-0.5, 0.5, rows), np.linspace(-0.5, 0.5, cols) * (cols / max(rows, 1)),
                             indexing="ij")
        xy = np.stack([xx.ravel(), yy.ravel()], -1)
    elif layout == "circle":
        phi = 2 * math.pi * np.arange(n) / n + rng.uniform(0, 2 * math.pi)
        xy = 0.5 * np.stack([np.cos(phi), np.sin(phi)], -1)
    else:
        raise ValueError(f"unknown camera layout {layout!r}; choose from {LAYOUTS}")
    xy = xy * (aperture / max_baseline(xy))
    xy = xy - xy[n // 2]
    return np.concatenate([xy, np.zeros((n, 1))], -1)


def max_baseline(xy: np.ndarray) -> float:
    """The largest distance between two of the points (n, 2 or 3)."""
    d = xy[:, None, :] - xy[None, :, :]
    return float(np.sqrt(np.max(np.sum(d * d, -1))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random 3 x 3 rotation (determinant +1)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def tilt_rotation(tilt_x: float, tilt_y: float) -> np.ndarray:
    """`Ry(tilt_y) @ Rx(tilt_x)` (radians): the plane normal is the view axis rotated about x, then about y (as
    `peeropt.Plane.at_distance`)."""
    cx, sx, cy, sy = math.cos(tilt_x), math.sin(tilt_x), math.cos(tilt_y), math.sin(tilt_y)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return ry @ rx


def pixel_rays(width: int, height: int, f: float, supersample: int) -> np.ndarray:
    """(H s, W s, 3) float64 reference-frame ray directions (z = 1) through the centres of the s x s
    sub-pixels of every pixel, pixel (0, 0) centred at (u, v) = (0, 0), principal point at the image centre."""
    s = supersample
    u = -0.5 + (np.arange(width * s) + 0.5) / s
    v = -0.5 + (np.arange(height * s) + 0.5) / s
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - (width - 1) / 2) / f, (vv - (height - 1) / 2) / f, np.ones_like(uu)], -1)


@dataclasses.dataclass
class Plane:
    """A textured plane in the reference frame: the points `p0 + a e1 + b e2` (a, b in metres), normal `n`.

    Texture coordinates: column `(a - a_min) / texel`, row `(b - b_min) / texel` (texel centres, as
    cv2.remap). `colour` (rows, cols, C) is premultiplied by `alpha` (rows, cols); alpha None is opaque.
    """

    p0: np.ndarray
    rotation: np.ndarray  # columns e1, e2, n
    texel: float = 1.0
    a_min: float = 0.0
    b_min: float = 0.0
    shape: tuple[int, int] = (1, 1)
    colour: np.ndarray | None = None
    alpha: np.ndarray | None = None

    @property
    def normal(self) -> np.ndarray:
        return self.rotation[:, 2]

    def hit_ab(self, centre: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """In-plane coordinates (a, b) in metres where rays (..., 3) from `centre` (3,) meet the plane."""
        n, e1, e2 = self.normal, self.rotation[:, 0], self.rotation[:, 1]
        t = ((self.p0 - centre) @ n) / (rays @ n)
        rel = centre - self.p0
        return rel @ e1 + t * (rays @ e1), rel @ e2 + t * (rays @ e2)

    def fit_extent(self, centres: np.ndarray, corner_rays: np.ndarray, texel: float, max_side: int = 4096):
        """Choose the texture window that every ray of every camera meets (the corner rays bound it: the image
        of the view rectangle on a plane in front of the camera is convex), with a 4-texel margin."""
        a, b = zip(*(self.hit_ab(c, corner_rays) for c in centres))
        a, b = np.concatenate(a), np.concatenate(b)
        side = max(np.ptp(a), np.ptp(b)) / texel + 9
        self.texel = texel * max(1.0, side / max_side)
        self.a_min, self.b_min = float(a.min()) - 4 * self.texel, float(b.min()) - 4 * self.texel
        cols = int(math.ceil((a.max() - self.a_min) / self.texel)) + 5
        rows = int(math.ceil((b.max() - self.b_min) / self.texel)) + 5
        self.shape = (rows, cols)

    def texture_coords(self, centre: np.ndarray, rays_dot: tuple) -> tuple[np.ndarray, np.ndarray]:
        """float32 (column, row) texture coordinates of the pre-dotted rays `(rays @ n, rays @ e1, rays @ e2)`
        from `centre`."""
        dn, d1, d2 = rays_dot
        n, e1, e2 = self.normal, self.rotation[:, 0], self.rotation[:, 1]
        rel = centre - self.p0
        t = (-(rel @ n)) / dn
        col = (rel @ e1 - self.a_min + t * d1) / self.texel
        row = (rel @ e2 - self.b_min + t * d2) / self.texel
        return col.astype(np.float32), row.astype(np.float32)

    def dots(self, rays: np.ndarray) -> tuple:
        return tuple(rays @ self.rotation[:, k] for k in (2, 0, 1))
