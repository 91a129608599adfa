"""Small procedural occluded scenes with known focal surfaces, rendered by exact ray casting (numpy).

A textured target (fronto-parallel plane, tilted plane or vertical cylinder) behind layers of random opaque
leaves, seen by cameras on a horizontal line of length `aperture` at Z = 0 looking along +Z (the world frame is
the centre camera's frame, OpenCV axes). Foliage density D is the fraction of a ray's path that the leaves
block: L layers, each covering q = 1 - (1 - D)^(1 / L) of its plane. Every pixel is the mean of 2 x 2
sub-pixel rays, so the texture is not aliased. Used by experiments/autofocus_accuracy.py and the autofocus
tests until the procedural scene renderer provides the same.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from peeropt import Recording


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    kind: str = "plane"  # "plane", "tilted-plane" or "cylinder"
    distance: float = 3.0  # target depth on the centre camera's axis (m)
    tilt_x_deg: float = 0.0  # tilted plane: rotation of the normal about x, then y (degrees)
    tilt_y_deg: float = 0.0
    radius: float = 0.8  # cylinder radius (m); its axis is vertical, its front at `distance`
    density: float = 0.0  # foliage density D in [0, 1)
    layers: int = 3  # foliage layers, spread uniformly in [foliage_near, foliage_far] x distance
    foliage_near: float = 0.3
    foliage_far: float = 0.6
    leaf: float = 0.06  # leaf cell size (m)
    aperture: float = 0.2  # camera line length (m)
    images: int = 15
    width: int = 96
    height: int = 64
    fov_deg: float = 50.0
    texture_px: float = 2.5  # target texture cell size in pixels at the target distance
    background: float = 0.0  # > 0: rays that miss a cylinder meet a textured wall at this multiple of `distance`;
    # 0: they see a uniform grey 0.5
    seed: int = 0


def _hash_uniform(i, j, seed: int) -> np.ndarray:
    """Deterministic uniforms in [0, 1) from integer lattice coordinates."""
    h = (np.asarray(i, np.int64) * 73856093) ^ (np.asarray(j, np.int64) * 19349663) ^ (seed * 83492791 + 12345)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF).astype(np.float64) / float(0x1000000)


def _target_hit(spec: SceneSpec, o: np.ndarray, d: np.ndarray):
    """Ray parameter t and texture coordinates (a, b) on the target, and a hit mask."""
    if spec.kind in ("plane", "tilted-plane"):
        ax, ay = math.radians(spec.tilt_x_deg), math.radians(spec.tilt_y_deg)
        Rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
        Ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
        R = Ry @ Rx
        n = R @ np.array([0.0, 0.0, 1.0])
        p0 = np.array([0.0, 0.0, spec.distance])
        t = ((p0 - o) @ n) / (d @ n)
        X = o + d * t[..., None]
        local = (X - p0) @ R  # plane coordinates in the tilted frame
        return t, local[..., 0], local[..., 1], t > 0
    if spec.kind == "cylinder":
        c = np.array([0.0, spec.distance + spec.radius])  # axis along y through (0, *, distance + r)
        ox, oz = o[0] - c[0], o[2] - c[1]
        dx, dz = d[..., 0], d[..., 2]
        a = dx**2 + dz**2
        b = 2 * (dx * ox + dz * oz)
        cc = ox**2 + oz**2 - spec.radius**2
        disc = b**2 - 4 * a * cc
        hit = disc >= 0
        t = (-b - np.sqrt(np.where(hit, disc, 0.0))) / (2 * a)
        X = o + d * t[..., None]
        arc = spec.radius * np.arctan2(X[..., 0] - c[0], -(X[..., 2] - c[1]))
        return t, arc, X[..., 1], hit & (t > 0)
    raise ValueError(f"unknown target kind {spec.kind!r}")


def render(spec: SceneSpec) -> tuple[Recording, dict]:
    """The recording and its ground truth: {"distance", "tilt_x_deg", "tilt_y_deg", "radius", "kind"}."""
    f = (spec.width / 2) / math.tan(math.radians(spec.fov_deg) / 2)
    cx, cy = (spec.width - 1) / 2, (spec.height - 1) / 2
    cell = spec.texture_px * spec.distance / f
    q = 1.0 - (1.0 - spec.density) ** (1.0 / spec.layers) if spec.density > 0 else 0.0
    depths = np.linspace(spec.foliage_near, spec.foliage_far, spec.layers) * spec.distance
    xs = np.linspace(-spec.aperture / 2, spec.aperture / 2, spec.images)
    sub = np.array([-0.25, 0.25])
    uu, vv = np.meshgrid(np.arange(spec.width, dtype=np.float64), np.arange(spec.height, dtype=np.float64))
    images = []
    for x_cam in xs:
        o = np.array([x_cam, 0.0, 0.0])
        acc = np.zeros((spec.height, spec.width))
        for su in sub:
            for sv in sub:
                d = np.stack([(uu + su - cx) / f, (vv + sv - cy) / f, np.ones_like(uu)], -1)
                t, a, b, hit = _target_hit(spec, o, d)
                val = _hash_uniform(np.floor(a / cell), np.floor(b / cell), spec.seed) * 0.8 + 0.1
                if spec.background <= 0:
                    val = np.where(hit, val, 0.5)
                elif not hit.all():
                    zb = spec.background * spec.distance
                    Xb = o + d * ((zb - o[2]) / d[..., 2])[..., None]
                    wall = _hash_uniform(np.floor(Xb[..., 0] / cell), np.floor(Xb[..., 1] / cell), spec.seed + 999)
                    val = np.where(hit, val, 0.1 + 0.8 * wall)
                for k in range(spec.layers - 1, -1, -1):  # far to near: nearer leaves overwrite
                    tz = depths[k]
                    Xo = o + d * tz
                    i, j = np.floor(Xo[..., 0] / spec.leaf), np.floor(Xo[..., 1] / spec.leaf)
                    covered = _hash_uniform(i, j, spec.seed * 7 + 101 + k) < q
                    leaf = 0.15 + 0.3 * _hash_uniform(i, j, spec.seed * 7 + 202 + k)
                    val = np.where(covered, leaf, val)
                acc += val
        images.append(acc / 4.0)
    n = spec.images
    rec = Recording(images=np.stack(images)[..., None].astype(np.float32), rotation=np.repeat(np.eye(3)[None], n, 0),
                    translation=np.stack([[x, 0.0, 0.0] for x in xs]), fx=np.full(n, f), fy=np.full(n, f),
                    cx=np.full(n, cx), cy=np.full(n, cy), source=f"procedural {spec.kind} D={spec.density:.2f}")
    truth = {"kind": spec.kind, "distance": spec.distance, "tilt_x_deg": spec.tilt_x_deg,
             "tilt_y_deg": spec.tilt_y_deg, "radius": spec.radius, "focal_px": f, "aperture": spec.aperture,
             "foliage_depths": depths.tolist()}
    return rec, truth
