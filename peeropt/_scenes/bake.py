"""Baking a scene (`peeropt._scenes.model.Scene`) for rendering: each surface's content sampled once on the host
into a texture in its own coordinates at `OVERSAMPLE` texels per pixel footprint of the centre camera, leaves
rasterised per thin layer into code textures, and the leaf presence calibrated so that the centre view hides the
requested fraction of the target (`build_scene_model`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._geometry.cameras import Intrinsics, Pose
from . import model as sc
from .baked import _TARGET, DuctRow, FenceModel, LeafLayers, SceneModel, SurfaceTexture, _pack
from .model import Scene, SceneError
from .raytrace import _trace

__all__ = ["OVERSAMPLE", "MAX_TEXELS", "Calibration", "build_scene_model"]


OVERSAMPLE = 1.5  # texels per pixel footprint of the centre camera
MAX_TEXELS = 2_500_000  # per surface texture (the texel grows beyond this)
_LEAF_CHUNK = 8192  # leaf outlines made at once while painting a layer (8192 x 32 vertices: 4 MB)


@eqx.filter_jit
def _centre_min_u(model: SceneModel, intrinsics: Intrinsics):
    rays = intrinsics.rays(jnp.float32)
    out = _trace(model, jnp.eye(3, dtype=jnp.float32), jnp.zeros(3, jnp.float32), rays)
    return out["min_u"], out["clean_labels"] == _TARGET


def _border_rays(intr: Intrinsics, n: int = 9) -> np.ndarray:
    """Camera-frame rays (M, 3) through points on the image border (pixel-edge hull), z = 1."""
    w, h = intr.width, intr.height
    us = np.linspace(-0.5, w - 0.5, n)
    vs = np.linspace(-0.5, h - 0.5, n)
    uv = np.concatenate([np.stack([us, np.full(n, -0.5)], 1), np.stack([us, np.full(n, h - 0.5)], 1),
                         np.stack([np.full(n, -0.5), vs], 1), np.stack([np.full(n, w - 0.5), vs], 1)])
    fx, fy, cx, cy = (float(np.asarray(a)) for a in (intr.fx, intr.fy, intr.cx, intr.cy))
    return np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], 1)


def _plane_extent(axis: int, value: float, R, t, rays, margin: float, other=(0, 1)):
    """Bounding box, in the coordinates `other`, of where border rays of all views meet X[axis] = value."""
    d = np.einsum("nij,mj->nmi", R, rays)
    da = d[..., axis]
    ok = da > 1e-6
    tt = (value - t[:, None, axis]) / np.where(ok, da, 1.0)
    ok &= tt > 0
    p = t[:, None, :] + tt[..., None] * d
    if not ok.any():
        return None
    q = p[ok][:, list(other)]
    lo, hi = q.min(0) - margin, q.max(0) + margin
    return lo, hi


def _grid(lo, hi, texel):
    """Texel centres covering [lo, hi] (2,) with at most MAX_TEXELS texels; returns xs, ys, texel."""
    span = np.maximum(hi - lo, 2 * texel)
    n = np.ceil(span / texel) + 1
    if n[0] * n[1] > MAX_TEXELS:
        texel = texel * math.sqrt(n[0] * n[1] / MAX_TEXELS)
        n = np.ceil(span / texel) + 1
    xs = lo[0] + np.arange(int(n[0])) * texel
    ys = lo[1] + np.arange(int(n[1])) * texel
    return xs, ys, float(texel)


def _texture(data: np.ndarray, xs, ys, texel, bits: int) -> SurfaceTexture:
    return SurfaceTexture(_pack(data, bits), jnp.asarray([xs[0], ys[0]], jnp.float32),
                          jnp.asarray(texel, jnp.float32))


def _bake_surface(texture, objects, xs, ys, scene, key, coverage=None):
    """(H, W, C [+ 1]) rendered bands of a surface on a grid, plus coverage when given."""
    img = sc.texture_image(texture, objects, xs, ys, scene, key)[..., list(scene.channels)]
    if coverage is None:
        return img
    return np.concatenate([img, coverage.astype(np.float32)[..., None]], axis=-1)


class Calibration(NamedTuple):
    probability: float  # calibrated leaf presence threshold p (1 = every candidate; 0 = no leaves)
    density: float  # measured hidden fraction of the target in the centre view (all occluders)
    fence_fraction: float  # the part of it hidden by the fence alone
    target_pixels: int  # target pixels of the centre view the fractions are counted over


def build_scene_model(scene: Scene, intrinsics: Intrinsics, T_world_camera: Pose | None = None,
                      *, calibrate: bool = True) -> tuple[SceneModel, Calibration]:
    """Bake a scene for rendering views of size `intrinsics` along `T_world_camera` (N,) and calibrate the
    leaf presence so that the centre view (identity pose) hides the requested fraction of the target.

    Textures cover the union of the views (plus a margin) at 1.5 texels per centre-camera pixel footprint.
    The centre camera (world origin, looking along +z) is always included.

    Raises:
        SceneError: the density cannot be met (the fence alone hides more, or too few leaf candidates), or the
            target is not visible in the centre view.
    """
    R, t = _view_poses(T_world_camera)
    rays = _border_rays(intrinsics)
    f = float(np.asarray(intrinsics.fx))
    bits = 8 if scene.sensor.dtype == "uint8" else 16
    tg = scene.target
    target, ducts = _bake_target(scene, R, t, rays, f, bits)
    backdrop, backdrop_depth = _bake_backdrop(scene, R, t, rays, f, bits)
    ground, ground_height = _bake_ground(scene, R, t, rays, f, bits)
    leaves = _bake_leaves(scene, R, t, rays, f, bits) if scene.foliage is not None else None
    model = SceneModel(
        target=target, target_depth=jnp.float32(tg.distance_m), ducts=ducts, backdrop=backdrop,
        backdrop_depth=backdrop_depth, ground=ground, ground_height=ground_height, leaves=leaves,
        fence=_fence_model(scene), sky=jnp.asarray(_spectrum(scene, scene.sky)),
        exposure=jnp.float32(scene.sensor.exposure), noise_std=jnp.float32(scene.sensor.noise_std),
        seed=jnp.asarray(scene.seed % (1 << 31), jnp.int32), channels=scene.channels, dtype=scene.sensor.dtype,
        bounded=tg.bounded, noisy=scene.sensor.noise_std > 0, occluder_order=_occluder_order(scene),
    )
    return _calibrate(model, scene, intrinsics) if calibrate else (model, Calibration(1.0, math.nan, math.nan, 0))


def _view_poses(T_world_camera: Pose | None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 3) rotations and (M, 3) translations (float64, `T_world_camera`) of the centre camera (first)
    followed by the given views."""
    eye = np.eye(3)[None]
    if T_world_camera is None:
        return eye, np.zeros((1, 3))
    R = np.concatenate([eye, np.asarray(T_world_camera.rotation, np.float64).reshape(-1, 3, 3)])
    t = np.concatenate([np.zeros((1, 3)), np.asarray(T_world_camera.translation, np.float64).reshape(-1, 3)])
    return R, t


def _spectrum(scene: Scene, material: str) -> np.ndarray:
    """The sensor response to the named material, in the scene's channels."""
    return sc.spectrum(scene.material_table[material], scene.sensor)[list(scene.channels)]


def _plane_grid(scene: Scene, z: float, R, t, rays, f: float):
    """Texel grid (xs, ys, texel) of the fronto-parallel plane at depth `z` metres seen by the views."""
    ext = _plane_extent(2, z, R, t, rays, 0.05 + 0.1 * z)
    if ext is None:
        raise SceneError(f"scene '{scene.name}': no view sees the plane at depth {z} m")
    return _grid(*ext, z / f / OVERSAMPLE)


def _bake_target(scene: Scene, R, t, rays, f: float, bits: int) -> tuple[SurfaceTexture, DuctRow | None]:
    """The target texture: a plane, or the unrolled surface of the ducts (with their `DuctRow`)."""
    tg = scene.target
    if tg.kind == "plane":
        xs, ys, texel = _plane_grid(scene, tg.distance_m, R, t, rays, f)
        cov = sc.silhouette_mask(tg, xs, ys) if tg.bounded else None
        return _texture(_bake_surface(tg.texture, tg.objects, xs, ys, scene, 1, cov), xs, ys, texel, bits), None
    r, s, n = tg.duct_radius_m, tg.duct_spacing_m, int(tg.duct_count)
    vertical = tg.duct_axis == "vertical"
    lo, hi = _plane_extent(2, tg.distance_m, R, t, rays, 0.05 + 0.1 * tg.distance_m)
    first = -0.5 * (n - 1) * s
    across = np.array([first - math.pi * r, -first + math.pi * r])
    if vertical:
        lo, hi = np.array([across[0], lo[1]]), np.array([across[1], hi[1]])
    else:
        lo, hi = np.array([lo[0], across[0]]), np.array([hi[0], across[1]])
    xs, ys, texel = _grid(lo, hi, tg.distance_m / f / OVERSAMPLE)
    target = _texture(_bake_surface(tg.texture, tg.objects, xs, ys, scene, 1), xs, ys, texel, bits)
    return target, DuctRow(jnp.float32(tg.distance_m), jnp.float32(r), jnp.float32(s), n, vertical)


def _bake_backdrop(scene: Scene, R, t, rays, f: float, bits: int):
    """The backdrop texture and depth (metres), or (None, None) without a backdrop."""
    if scene.backdrop is None:
        return None, None
    z = scene.backdrop.distance_m
    xs, ys, texel = _plane_grid(scene, z, R, t, rays, f)
    backdrop = _texture(_bake_surface(scene.backdrop.texture, (), xs, ys, scene, 2), xs, ys, texel, bits)
    return backdrop, jnp.float32(z)


def _bake_ground(scene: Scene, R, t, rays, f: float, bits: int):
    """The ground texture (x, z) up to the farthest surface and its height (metres), or (None, None) without a
    ground or when no view sees it."""
    if scene.ground is None:
        return None, None
    tg = scene.target
    h = scene.ground.height_m
    far = scene.backdrop.distance_m if scene.backdrop else (
        tg.distance_m + 2 * tg.duct_radius_m if tg.kind == "ducts" else (50.0 if tg.bounded else tg.distance_m))
    ext = _plane_extent(1, h, R, t, rays, 0.1, other=(0, 2))
    if ext is None:
        return None, None
    lo, hi = ext
    hi[1] = min(hi[1], far + 0.1)
    lo[1] = max(lo[1], 0.0)
    z_near = max(lo[1], 0.2)
    xs, zs, texel = _grid(lo, np.maximum(hi, lo + 0.1), z_near / f / OVERSAMPLE)
    ground = _texture(_bake_surface(scene.ground.texture, (), xs, zs, scene, 3), xs, zs, texel, bits)
    return ground, jnp.float32(h)


def _fence_model(scene: Scene) -> FenceModel | None:
    """The fence's bars and colour, or None without a fence."""
    fz = scene.fence
    if fz is None:
        return None
    normals = np.array([[math.cos(a), math.sin(a)] for a in fz.normal_angles_rad], np.float32)
    return FenceModel(jnp.float32(fz.distance_m), jnp.float32(fz.bar_width_m), jnp.float32(fz.spacing_m),
                      jnp.float32(fz.offset_m), jnp.asarray(normals), jnp.asarray(_spectrum(scene, fz.material)))


def _occluder_order(scene: Scene) -> tuple[tuple[str, int], ...]:
    """The occluders ((kind, index): the fence, then leaf layers) from far to near (ties keep that order)."""
    order: list[tuple[float, str, int]] = []
    if scene.fence is not None:
        order.append((scene.fence.distance_m, "fence", 0))
    if scene.foliage is not None:
        order += [(z, "leaf", k) for k, z in enumerate(scene.foliage.depths_m)]
    order.sort(key=lambda o: -o[0])
    return tuple((kind, k) for _, kind, k in order)


def _bake_leaves(scene: Scene, R, t, rays, f, bits: int) -> LeafLayers:
    fol = scene.foliage
    textures, origins, texels, offsets, u0s, spectra = [], [], [], [], [], []
    offset = 0
    for k, z in enumerate(fol.depths_m):
        lo, hi = _plane_extent(2, z, R, t, rays, 0.05 + 0.1 * z)
        xs, ys, texel = _grid(lo, hi, z / f / OVERSAMPLE)
        cand = sc.leaf_candidates(fol, scene.seed, k, (xs[0], xs[-1]), (ys[0], ys[-1]))
        order = np.argsort(cand["u0"], kind="stable")  # rank -> candidate
        layer = np.full((len(ys), len(xs)), -1, np.int32)
        # Paint in decreasing rank so that each texel ends up with its lowest-rank (lowest u0) candidate: the
        # outlines of a chunk of ranks at a time (one polygon per leaf in a Python loop took ~90 % of a bake).
        for first in range(0, len(order), _LEAF_CHUNK)[::-1]:
            ranks = order[first:first + _LEAF_CHUNK]
            polys = sc.leaf_polygons(cand["center"][ranks], cand["length"][ranks], cand["angle"][ranks],
                                     fol.leaf_aspect)
            sc.paint_ranked(polys, xs, ys, layer, first=first)
        textures.append(layer)
        origins.append((xs[0], ys[0]))
        texels.append(texel)
        offsets.append(offset)
        u0s.append(cand["u0"][order])
        spectra.append(sc.leaf_spectra(fol, cand, scene)[order][:, list(scene.channels)])
        offset += len(order)
    ht = max(a.shape[0] for a in textures)
    wt = max(a.shape[1] for a in textures)
    stack = np.full((len(textures), ht, wt), -1, np.int32)
    for k, a in enumerate(textures):
        stack[k, : a.shape[0], : a.shape[1]] = a
    return LeafLayers(jnp.asarray(stack), jnp.asarray(np.array(origins), jnp.float32),
                      jnp.asarray(texels, jnp.float32), jnp.asarray(fol.depths_m, jnp.float32),
                      jnp.asarray(offsets, jnp.int32), jnp.asarray(np.concatenate(u0s), jnp.float32),
                      _pack(np.concatenate(spectra), bits), jnp.asarray([len(u) for u in u0s], jnp.int32),
                      jnp.float32(1.0))


def _calibrate(model: SceneModel, scene: Scene, intrinsics: Intrinsics) -> tuple[SceneModel, Calibration]:
    min_u, is_target = (np.asarray(a) for a in _centre_min_u(model, intrinsics))
    v = np.sort(min_u[is_target])
    n = v.size
    if n == 0:
        raise SceneError(f"scene '{scene.name}': the centre view sees no target")
    fence_fraction = float(np.mean(v < 0))
    if scene.foliage is None:
        return model, Calibration(1.0, fence_fraction, fence_fraction, n)
    want = scene.foliage.density
    # Hidden fraction for p just above each distinct min-u value (each is a whole leaf: many pixels share it);
    # pick the one nearest to the request.
    vals, counts = np.unique(v[(v >= 0) & (v < 1.0)], return_counts=True)
    fractions = np.concatenate([[fence_fraction], fence_fraction + np.cumsum(counts) / n])
    best = int(np.argmin(np.abs(fractions - want)))
    if best == 0:
        p = 0.0 if vals.size == 0 else float(0.5 * vals[0])
    elif best < vals.size:
        p = float(0.5 * (vals[best - 1] + vals[best]))
    else:
        p = float(np.nextafter(np.float32(vals[-1]), np.float32(2.0)))
    if fractions[-1] < want - 0.02:
        raise SceneError(f"scene '{scene.name}': density {want} unreachable, all leaf candidates hide only "
                         f"{fractions[-1]:.3f}; use more layers or longer leaves")
    got = float(np.mean(v < p))
    if abs(got - want) > 0.02:
        raise SceneError(f"scene '{scene.name}': density {want} cannot be met (the fence alone hides "
                         f"{fence_fraction:.3f} of the target)")
    return model.with_probability(p), Calibration(p, got, fence_fraction, n)
