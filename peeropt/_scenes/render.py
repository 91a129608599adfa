"""A JAX renderer of procedural occluded scenes, with ground truth, and `simulate` that makes recordings.

Design (CPU speed): each surface's content is baked once on the host into a texture in its own coordinates
(`peeropt._scenes.model` gives content as a function of position), at 1.5 texels per pixel footprint of the centre
camera, its bands packed into one 32-bit word per texel. Leaves are rasterised per thin layer into a code
texture: which leaf candidate covers each texel (candidates are numbered by their presence value u0 and the
lowest number wins). A view then costs, per pixel, a few ray-plane / ray-cylinder intersections, one lookup
per surface and per leaf layer, and analytic fence bars. A leaf candidate is present
when u0 < p; p is calibrated so that the hidden fraction of the target in the centre view equals the requested
density (presence sets are nested in p, so the fraction is monotone in p and the calibration is a quantile).

Convention (docs/conventions.md): world = the centre camera's frame (OpenCV axes, metres); poses
`T_world_camera`; pixel (0, 0) centred at (u, v) = (0, 0). Depth is the camera-frame z of the surface a pixel
sees (0 where it sees nothing). Occluder masks are 1 where an occluder (leaf or fence) is seen; the alpha of a
recording is their complement.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt8, UInt32

from .._geometry.cameras import Camera, Intrinsics, Pose, pinhole_from_fov, rotation_xyz
from .._geometry.motions import Motion, motion_by_name
from .._io.recordings import Recording
from . import model as sc
from .model import Scene, SceneError

__all__ = [
    "SceneModel",
    "Views",
    "GroundTruth",
    "build_scene_model",
    "render_views",
    "render_reference",
    "occluded",
    "simulate",
    "load_motion_file",
    "resolve_motion",
    "LABELS",
]

# Per-pixel labels of what a pixel sees.
LABELS = {"sky": 0, "target": 1, "backdrop": 2, "ground": 3, "leaf": 4, "fence": 5}
_SKY, _TARGET, _BACKDROP, _GROUND, _LEAF, _FENCE = range(6)

OVERSAMPLE = 1.5  # texels per pixel footprint of the centre camera
MAX_TEXELS = 2_500_000  # per surface texture (the texel grows beyond this)
_NO_LEAF = 2.0  # min-u value of a texel no leaf candidate covers (u0 < 1 always)
_LIGHT = np.array([-0.35, -0.55, -0.75]) / np.linalg.norm([-0.35, -0.55, -0.75])  # towards the light


class Packed(eqx.Module):
    """Values in [0, 1] of C channels packed into uint32 words (a CPU gathers one scalar word far faster than a
    row of floats): channel c is bits [shift, shift + bits) of word `layout[c][0]`."""

    words: UInt32[Array, "nw ..."]
    layout: tuple[tuple[int, int, int], ...] = eqx.field(static=True)

    def at(self, index) -> Float[Array, "*index c"]:
        """Unpacked float32 channels of the entries at integer `index` (any shape)."""
        got = [w.reshape(-1).at[index].get(mode="promise_in_bounds") for w in self.words]
        return _unpack(got, self.layout)


def _pack(values: np.ndarray, bits: int) -> Packed:
    """Pack (..., C) values in [0, 1] at `bits` (8 or 16) per channel."""
    v = np.clip(np.asarray(values, np.float64), 0.0, 1.0)
    per_word = 32 // bits
    c = v.shape[-1]
    nw = -(-c // per_word)
    words = np.zeros((nw,) + v.shape[:-1], np.uint32)
    layout = []
    for ch in range(c):
        w, shift = ch // per_word, (ch % per_word) * bits
        q = np.round(v[..., ch] * ((1 << bits) - 1)).astype(np.uint32)
        words[w] |= q << np.uint32(shift)
        layout.append((w, shift, bits))
    return Packed(jnp.asarray(words), tuple(layout))


def _unpack(words, layout):
    return jnp.stack([((words[w] >> shift) & ((1 << b) - 1)).astype(jnp.float32) * (1.0 / ((1 << b) - 1))
                      for w, shift, b in layout], axis=-1)


class SurfaceTexture(eqx.Module):
    """A baked surface: texel (row j, column i) is centred at surface coordinates origin + (i, j) * texel.

    `texels` packs the rendered bands and, for bounded targets, a last coverage channel.
    """

    texels: Packed
    origin: Float[Array, 2]
    texel: Float[Array, ""]


class LeafLayers(eqx.Module):
    """K fronto-parallel leaf layers.

    The candidates of each layer are numbered by increasing presence value u0 (their rank). `codes` holds per
    texel the lowest rank of the candidates covering it (-1 = none), so one integer gives both whether the
    texel is hidden (rank < the layer's `present` count: exactly the candidates with u0 < p) and its colour.
    """

    codes: Int[Array, "k ht wt"]
    origin: Float[Array, "k 2"]
    texel: Float[Array, " k"]
    depth: Float[Array, " k"]
    offsets: Int[Array, " k"]  # first entry of each layer in `u0` and `spectra`
    u0: Float[Array, " b"]  # presence values, increasing within each layer
    spectra: Packed  # (b,) entries of the rendered bands
    present: Int[Array, " k"]  # candidates of each layer with u0 < probability
    probability: Float[Array, ""]  # the calibrated presence threshold p


class FenceModel(eqx.Module):
    """Straight bars in the plane z = depth: for each family with unit normal n, bar centres at n.(x, y) =
    offset + k * spacing."""

    depth: Float[Array, ""]
    width: Float[Array, ""]
    spacing: Float[Array, ""]
    offset: Float[Array, ""]
    normals: Float[Array, "f 2"]
    spectrum: Float[Array, " c"]


class DuctRow(eqx.Module):
    """`count` cylinders of `radius` whose axes lie at depth front + radius, spaced `spacing` across."""

    front: Float[Array, ""]
    radius: Float[Array, ""]
    spacing: Float[Array, ""]
    count: int = eqx.field(static=True)
    vertical: bool = eqx.field(static=True)


class SceneModel(eqx.Module):
    """Everything the renderer needs: baked textures, layer geometry, sensor settings (a pytree)."""

    target: SurfaceTexture
    target_depth: Float[Array, ""]
    ducts: DuctRow | None
    backdrop: SurfaceTexture | None
    backdrop_depth: Float[Array, ""] | None
    ground: SurfaceTexture | None
    ground_height: Float[Array, ""] | None
    leaves: LeafLayers | None
    fence: FenceModel | None
    sky: Float[Array, " c"]
    exposure: Float[Array, ""]
    noise_std: Float[Array, ""]
    seed: Int[Array, ""]
    channels: tuple[int, ...] = eqx.field(static=True)  # rendered bands (indices into R, G, B, NIR, thermal)
    dtype: str = eqx.field(static=True)
    bounded: bool = eqx.field(static=True)
    noisy: bool = eqx.field(static=True)
    # Occluders from far to near: ("fence", 0) or ("leaf", k); painted in this order, the nearest wins.
    occluder_order: tuple[tuple[str, int], ...] = eqx.field(static=True)

    def with_probability(self, p: float) -> SceneModel:
        """The model with leaf candidates of u0 < p present (p concrete)."""
        lv = self.leaves
        u0, off = np.asarray(lv.u0), np.append(np.asarray(lv.offsets), lv.u0.shape[0])
        present = [int(np.sum(u0[off[k] : off[k + 1]] < p)) for k in range(len(off) - 1)]
        lv = eqx.tree_at(lambda x: (x.present, x.probability), lv,
                         (jnp.asarray(present, jnp.int32), jnp.asarray(p, jnp.float32)))
        return eqx.tree_at(lambda m: m.leaves, self, lv)


class Views(NamedTuple):
    """Renderings of N views.

    Attributes:
        image: (N, H, W, C) pixels in the sensor's type.
        mask: (N, H, W) bool, True where an occluder is seen (ground truth).
        depth: (N, H, W) float32 camera-frame depth of the surface seen (0 = nothing).
        clean: (N, H, W, C) the same views without occluders and without noise.
        labels: (N, H, W) uint8 what each pixel sees (`LABELS`).
        clean_labels: (N, H, W) uint8 what each pixel would see without occluders.
    """

    image: Array
    mask: Bool[Array, "n h w"]
    depth: Float[Array, "n h w"]
    clean: Array
    labels: UInt8[Array, "n h w"]
    clean_labels: UInt8[Array, "n h w"]


# ------------------------------------------------------------------------------------------ rendering


def _sample(tex: SurfaceTexture, x, y):
    """Bilinear sample (H, W, C) of a texture at surface coordinates x, y (H, W); clamped at the border."""
    _, ht, wt = tex.texels.words.shape
    fx = jnp.clip((x - tex.origin[0]) / tex.texel, 0.0, wt - 1.0)
    fy = jnp.clip((y - tex.origin[1]) / tex.texel, 0.0, ht - 1.0)
    x0 = jnp.minimum(jnp.floor(fx), wt - 2.0)
    y0 = jnp.minimum(jnp.floor(fy), ht - 2.0)
    ax, ay = (fx - x0)[..., None], (fy - y0)[..., None]
    i00 = y0.astype(jnp.int32) * wt + x0.astype(jnp.int32)
    g = tex.texels.at
    top = g(i00) * (1 - ax) + g(i00 + 1) * ax
    bottom = g(i00 + wt) * (1 - ax) + g(i00 + wt + 1) * ax
    return top * (1 - ay) + bottom * ay


def _leaf_lookup(leaves: LeafLayers, k: int, x, y):
    """(present, index) (H, W) of the leaf candidate covering layer k at x, y (nearest texel): whether a present
    candidate covers it, and its entry in `u0` / `spectra` (meaningful where a candidate covers it)."""
    _, ht, wt = leaves.codes.shape
    fi = jnp.round((x - leaves.origin[k, 0]) / leaves.texel[k])
    fj = jnp.round((y - leaves.origin[k, 1]) / leaves.texel[k])
    inside = (fi >= 0) & (fi <= wt - 1) & (fj >= 0) & (fj <= ht - 1)
    flat = jnp.clip(fj, 0, ht - 1).astype(jnp.int32) * wt + jnp.clip(fi, 0, wt - 1).astype(jnp.int32)
    code = leaves.codes[k].reshape(ht * wt).at[flat].get(mode="promise_in_bounds")
    code = jnp.where(inside, code, -1)
    return (code >= 0) & (code < leaves.present[k]), leaves.offsets[k] + jnp.maximum(code, 0), code >= 0


def _fence_hit(fence: FenceModel, x, y):
    """(inside a bar (H, W), shading across the round bar (H, W)) at fence-plane coordinates x, y."""
    inside = jnp.zeros(x.shape, bool)
    shade = jnp.ones(x.shape, x.dtype)
    half = 0.5 * fence.width
    for f in range(fence.normals.shape[0]):
        q = x * fence.normals[f, 0] + y * fence.normals[f, 1] - fence.offset
        r = q - fence.spacing * jnp.round(q / fence.spacing)  # signed distance to the nearest bar centre
        hit = jnp.abs(r) < half
        s = 0.55 + 0.45 * jnp.sqrt(jnp.clip(1.0 - (r / half) ** 2, 0.0, 1.0))
        shade = jnp.where(hit & ~inside, s, shade)
        inside = inside | hit
    return inside, shade


def _plane_t(c, d, axis: int, value):
    """Ray parameter where c + t d meets the plane X[axis] = value, and whether it does so in front."""
    da = d[..., axis]
    ok = da > 1e-9
    t = (value - c[axis]) / jnp.where(ok, da, 1.0)
    return jnp.where(ok, t, 0.0), ok & (t > 0)


def _ducts_hit(model: SceneModel, c, d):
    """Nearest duct hit: (t, hit, texture x, texture y, shading) each (H, W)."""
    ducts = model.ducts
    a = 0 if ducts.vertical else 1  # across the ducts
    b = 1 - a  # along the ducts
    r, s = ducts.radius, ducts.spacing
    z_axis = ducts.front + r
    t_ax, _ = _plane_t(c, d, 2, z_axis)
    first = -0.5 * (ducts.count - 1) * s
    k0 = jnp.round((c[a] + t_ax * d[..., a] - first) / s)
    t_best = jnp.full(d.shape[:-1], jnp.inf, d.dtype)
    centre = jnp.zeros(d.shape[:-1], d.dtype)
    # Front halves only: besides the duct nearest to where the ray crosses the axis depth, only the neighbour
    # on the side the ray comes from can be in its way.
    towards = -jnp.sign(d[..., a])
    for dk in (0.0, 1.0):
        k = jnp.clip(k0 + dk * towards, 0, ducts.count - 1)
        xk = first + k * s
        ox, oz = c[a] - xk, c[2] - z_axis
        qa = d[..., a] ** 2 + d[..., 2] ** 2
        qb = 2.0 * (d[..., a] * ox + d[..., 2] * oz)
        qc = ox**2 + oz**2 - r**2
        disc = qb**2 - 4.0 * qa * qc
        # Double where: no sqrt of a negative discriminant (rays that miss this duct).
        tk = (-qb - jnp.sqrt(jnp.where(disc >= 0, disc, 0.0))) / (2.0 * qa)
        take = (disc >= 0) & (tk > 0) & (tk < t_best)
        t_best = jnp.where(take, tk, t_best)
        centre = jnp.where(take, xk, centre)
    hit = jnp.isfinite(t_best)
    t = jnp.where(hit, t_best, 0.0)
    na = (c[a] + t * d[..., a] - centre) / r
    nz = (c[2] + t * d[..., 2] - z_axis) / r
    arc = r * jnp.arctan2(na, -nz)  # arc length from the duct's front line
    along = c[b] + t * d[..., b]
    tx, ty = (centre + arc, along) if ducts.vertical else (along, centre + arc)
    light_a, light_z = (_LIGHT[0], _LIGHT[2]) if ducts.vertical else (_LIGHT[1], _LIGHT[2])
    shade = 0.35 + 0.65 * jnp.maximum(0.0, na * light_a + nz * light_z)
    return t, hit, tx, ty, shade


def _background(model: SceneModel, c, d):
    """The occluder-free scene along rays c + t d (d (H, W, 3) with camera z = 1): spectra, t, labels."""
    shape = d.shape[:-1]
    t_bg = jnp.full(shape, jnp.inf, d.dtype)
    nc = len(model.channels)
    col = jnp.broadcast_to(model.sky, shape + (nc,))
    lab = jnp.zeros(shape, jnp.uint8)

    def paint(t, hit, value, label, t_bg, col, lab):
        take = hit & (t < t_bg)
        return (jnp.where(take, t, t_bg), jnp.where(take[..., None], value, col),
                jnp.where(take, jnp.uint8(label), lab))

    if model.ducts is None:
        t, hit = _plane_t(c, d, 2, model.target_depth)
        v = _sample(model.target, c[0] + t * d[..., 0], c[1] + t * d[..., 1])
        if model.bounded:
            hit = hit & (v[..., nc] > 0.5)
        t_bg, col, lab = paint(t, hit, v[..., :nc], _TARGET, t_bg, col, lab)
    else:
        t, hit, tx, ty, shade = _ducts_hit(model, c, d)
        v = _sample(model.target, tx, ty)[..., :nc]
        lit = np.array([ch != 4 for ch in model.channels])  # light shades reflectance, not temperature
        v = jnp.where(lit[None, None, :], v * shade[..., None], v)
        t_bg, col, lab = paint(t, hit, v, _TARGET, t_bg, col, lab)
    if model.backdrop is not None:
        t, hit = _plane_t(c, d, 2, model.backdrop_depth)
        v = _sample(model.backdrop, c[0] + t * d[..., 0], c[1] + t * d[..., 1])
        t_bg, col, lab = paint(t, hit, v[..., :nc], _BACKDROP, t_bg, col, lab)
    if model.ground is not None:
        t, hit = _plane_t(c, d, 1, model.ground_height)
        v = _sample(model.ground, c[0] + t * d[..., 0], c[2] + t * d[..., 2])
        t_bg, col, lab = paint(t, hit, v[..., :nc], _GROUND, t_bg, col, lab)
    return col, t_bg, lab


def _occluders(model: SceneModel, c, d, t_bg):
    """Occluders in front of the background: (mask, spectra, t, labels, min_u) each (H, W[, 5]).

    min_u is the lowest presence value u0 of any leaf candidate in front of the background (2 = none) and
    -1 where the fence hides the background: the pixel is hidden exactly when min_u < p.
    """
    shape = d.shape[:-1]
    mask = jnp.zeros(shape, bool)
    t_occ = jnp.zeros(shape, d.dtype)
    lab = jnp.zeros(shape, jnp.uint8)
    leaf = jnp.full(shape, -1, jnp.int32)  # the visible leaf candidate (colour gathered once at the end)
    fence_shade = jnp.ones(shape, d.dtype)
    min_u = jnp.full(shape, _NO_LEAF, d.dtype)
    for kind, k in model.occluder_order:
        if kind == "fence":
            f = model.fence
            t, front = _plane_t(c, d, 2, f.depth)
            inside, shade = _fence_hit(f, c[0] + t * d[..., 0], c[1] + t * d[..., 1])
            occ = front & (t < t_bg) & inside
            fence_shade = jnp.where(occ, shade, fence_shade)
            min_u = jnp.where(occ, -1.0, min_u)
            label = _FENCE
        else:
            lv = model.leaves
            t, front = _plane_t(c, d, 2, lv.depth[k])
            present, idx, covered = _leaf_lookup(lv, k, c[0] + t * d[..., 0], c[1] + t * d[..., 1])
            valid = front & (t < t_bg)
            # For the calibration only (unused outputs cost nothing once compiled away).
            u = jnp.where(covered, lv.u0.at[idx].get(mode="promise_in_bounds"), _NO_LEAF)
            min_u = jnp.where(valid & (u < min_u) & (min_u >= 0), u, min_u)
            occ = valid & present
            leaf = jnp.where(occ, idx, leaf)
            label = _LEAF
        mask = mask | occ
        t_occ = jnp.where(occ, t, t_occ)
        lab = jnp.where(occ, jnp.uint8(label), lab)
    nc = len(model.channels)
    col = jnp.zeros(shape + (nc,), d.dtype)
    if model.leaves is not None:
        leaf_col = model.leaves.spectra.at(jnp.maximum(leaf, 0))  # leaf >= 0 wherever it is used
        col = jnp.where((lab == _LEAF)[..., None], leaf_col, col)
    if model.fence is not None:
        lit = np.array([ch != 4 for ch in model.channels])
        fence_col = model.fence.spectrum[None, None, :] * jnp.where(lit[None, None, :], fence_shade[..., None], 1.0)
        col = jnp.where((lab == _FENCE)[..., None], fence_col, col)
    return mask, col, t_occ, lab, min_u


def _world_rays(R, rays):
    """World directions R @ ray (H, W, 3) written out elementwise: XLA fuses it into its consumers (a (H W, 3)
    matrix product would not be)."""
    x, y = rays[..., 0], rays[..., 1]
    return jnp.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] for i in range(3)], axis=-1)


def _trace(model: SceneModel, R, t, rays, occluders: bool = True):
    d = _world_rays(R, rays)  # camera-frame z of every ray is 1, so ray parameters are depths
    bg, t_bg, lab_bg = _background(model, t, d)
    depth_bg = jnp.where(jnp.isfinite(t_bg), t_bg, 0.0)
    if not occluders or (model.leaves is None and model.fence is None):
        false = jnp.zeros(t_bg.shape, bool)
        return dict(spectra=bg, clean=bg, mask=false, depth=depth_bg, clean_depth=depth_bg, labels=lab_bg,
                    clean_labels=lab_bg, min_u=jnp.full(t_bg.shape, _NO_LEAF, bg.dtype))
    mask, col, t_occ, lab, min_u = _occluders(model, t, d, t_bg)
    return dict(spectra=jnp.where(mask[..., None], col, bg), clean=bg, mask=mask,
                depth=jnp.where(mask, t_occ, depth_bg), clean_depth=depth_bg, labels=jnp.where(mask, lab, lab_bg),
                clean_labels=lab_bg, min_u=min_u)


def _hash_u32(*keys):
    h = jnp.uint32(0x9E3779B9)
    for k in keys:
        x = h ^ (jnp.asarray(k).astype(jnp.uint32) + jnp.uint32(0x632BE5AB))
        x = x ^ (x >> 16)
        x = x * jnp.uint32(0x7FEB352D)
        x = x ^ (x >> 15)
        x = x * jnp.uint32(0x846CA68B)
        h = x ^ (x >> 16)
    return h


def _expose(model: SceneModel, spectra, index, noisy: bool):
    """Sensor: pick the bands, apply exposure (not to the thermal band), noise, and quantise."""
    v = spectra
    thermal = np.array([ch == 4 for ch in model.channels])
    v = v * jnp.where(thermal, 1.0, model.exposure)[None, None, :]
    if noisy and model.noisy:
        h, w, ch = v.shape
        pix = jnp.arange(h * w * ch, dtype=jnp.uint32).reshape(h, w, ch)
        bits = _hash_u32(pix, index, model.seed, 0x5E115)
        # Irwin-Hall: the sum of four uniform bytes is close to Gaussian (mean 510, sd 147.8).
        total = sum(((bits >> s) & 0xFF).astype(jnp.float32) for s in (0, 8, 16, 24))
        v = v + model.noise_std * (total - 510.0) / 147.8
    if model.dtype == "float32":
        return v.astype(jnp.float32)
    top = {"uint8": 255.0, "uint16": 65535.0}[model.dtype]
    return jnp.round(jnp.clip(v, 0.0, 1.0) * top).astype(model.dtype)


@eqx.filter_jit
def render_views(model: SceneModel, T_world_camera: Pose, intrinsics: Intrinsics, indices, *,
                 batch: int = 1) -> Views:
    """Render N views of a scene: jit-compiled, vmapped over `batch` poses at a time (`lax.map`), which bounds
    memory; on a CPU one at a time is fastest.

    Args:
        model: the baked scene (`build_scene_model`).
        T_world_camera: Pose batched (N,).
        intrinsics: unbatched intrinsics shared by the views (width, height static).
        indices: (N,) int image numbers that seed the sensor noise of each view.
        batch: views vmapped together (static).

    Returns:
        Views with (N, H, W, ...) arrays.
    """
    rays = intrinsics.rays(jnp.float32)

    def one(args):
        R, t, i = args
        out = _trace(model, R.astype(jnp.float32), t.astype(jnp.float32), rays)
        return Views(_expose(model, out["spectra"], i, True), out["mask"], out["depth"],
                     _expose(model, out["clean"], i, False), out["labels"], out["clean_labels"])

    xs = (T_world_camera.rotation, T_world_camera.translation, jnp.asarray(indices))
    return jax.lax.map(one, xs, batch_size=None if batch <= 1 else int(batch))


@eqx.filter_jit
def render_reference(model: SceneModel, camera: Camera):
    """The clean image of a virtual camera (no occluders, no noise): (image (H, W, C), depth (H, W),
    labels (H, W)) for an unbatched `camera`."""
    rays = camera.intrinsics.rays(jnp.float32)
    T = camera.T_world_camera
    out = _trace(model, T.rotation.astype(jnp.float32), T.translation.astype(jnp.float32), rays, occluders=False)
    return _expose(model, out["clean"], 0, False), out["clean_depth"], out["clean_labels"]


@eqx.filter_jit
def _centre_min_u(model: SceneModel, intrinsics: Intrinsics):
    rays = intrinsics.rays(jnp.float32)
    out = _trace(model, jnp.eye(3, dtype=jnp.float32), jnp.zeros(3, jnp.float32), rays)
    return out["min_u"], out["clean_labels"] == _TARGET


def _segment_blocked(model: SceneModel, x, c):
    """Whether the segment from camera centre c (3,) to points x (P, 3) crosses a present occluder."""
    blocked = jnp.zeros(x.shape[:1], bool)
    dz = x[:, 2] - c[2]
    for kind, k in model.occluder_order:
        z = model.fence.depth if kind == "fence" else model.leaves.depth[k]
        ok = jnp.abs(dz) > 1e-9
        s = (z - c[2]) / jnp.where(ok, dz, 1.0)
        between = ok & (s > 0) & (s < 1)
        px = c[0] + s * (x[:, 0] - c[0])
        py = c[1] + s * (x[:, 1] - c[1])
        if kind == "fence":
            hit, _ = _fence_hit(model.fence, px, py)
        else:
            hit, _, _ = _leaf_lookup(model.leaves, k, px, py)
        blocked = blocked | (between & hit)
    return blocked


@eqx.filter_jit
def occluded(model: SceneModel, points_world: Float[Array, "p 3"], camera_centres: Float[Array, "n 3"]):
    """(N, P) bool: True where the straight line from camera centre n to world point p crosses an occluder.

    Leaves outside the baked layer extent (the union of the recorded views, plus a margin) count as absent.
    """
    pts = jnp.asarray(points_world, jnp.float32)
    cs = jnp.asarray(camera_centres, jnp.float32)
    return jax.vmap(lambda c: _segment_blocked(model, pts, c))(cs)


# ------------------------------------------------------------------------------------------ baking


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
    eye = np.eye(3)[None]
    if T_world_camera is None:
        R, t = eye, np.zeros((1, 3))
    else:
        R = np.concatenate([eye, np.asarray(T_world_camera.rotation, np.float64).reshape(-1, 3, 3)])
        t = np.concatenate([np.zeros((1, 3)), np.asarray(T_world_camera.translation, np.float64).reshape(-1, 3)])
    rays = _border_rays(intrinsics)
    f = float(np.asarray(intrinsics.fx))
    mats = scene.material_table
    spec = lambda name: sc.spectrum(mats[name], scene.sensor)[list(scene.channels)]
    bits = 8 if scene.sensor.dtype == "uint8" else 16
    tg = scene.target

    def plane_grid(z, margin_scale=0.1):
        ext = _plane_extent(2, z, R, t, rays, 0.05 + margin_scale * z)
        if ext is None:
            raise SceneError(f"scene '{scene.name}': no view sees the plane at depth {z} m")
        return _grid(*ext, z / f / OVERSAMPLE)

    # Target: a plane, or the unrolled surface of the ducts.
    if tg.kind == "plane":
        xs, ys, texel = plane_grid(tg.distance_m)
        cov = sc.silhouette_mask(tg, xs, ys) if tg.bounded else None
        target = _texture(_bake_surface(tg.texture, tg.objects, xs, ys, scene, 1, cov), xs, ys, texel, bits)
        ducts = None
    else:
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
        ducts = DuctRow(jnp.float32(tg.distance_m), jnp.float32(r), jnp.float32(s), n, vertical)

    backdrop = backdrop_depth = None
    if scene.backdrop is not None:
        z = scene.backdrop.distance_m
        xs, ys, texel = plane_grid(z)
        backdrop = _texture(_bake_surface(scene.backdrop.texture, (), xs, ys, scene, 2), xs, ys, texel, bits)
        backdrop_depth = jnp.float32(z)

    ground = ground_height = None
    if scene.ground is not None:
        h = scene.ground.height_m
        far = scene.backdrop.distance_m if scene.backdrop else (
            tg.distance_m + 2 * tg.duct_radius_m if tg.kind == "ducts" else (50.0 if tg.bounded else tg.distance_m))
        ext = _plane_extent(1, h, R, t, rays, 0.1, other=(0, 2))
        if ext is not None:
            lo, hi = ext
            hi[1] = min(hi[1], far + 0.1)
            lo[1] = max(lo[1], 0.0)
            z_near = max(lo[1], 0.2)
            xs, zs, texel = _grid(lo, np.maximum(hi, lo + 0.1), z_near / f / OVERSAMPLE)
            ground = _texture(_bake_surface(scene.ground.texture, (), xs, zs, scene, 3), xs, zs, texel, bits)
            ground_height = jnp.float32(h)

    fence = None
    order: list[tuple[float, str, int]] = []
    if scene.fence is not None:
        fz = scene.fence
        normals = np.array([[math.cos(a), math.sin(a)] for a in fz.normal_angles_rad], np.float32)
        fence = FenceModel(jnp.float32(fz.distance_m), jnp.float32(fz.bar_width_m), jnp.float32(fz.spacing_m),
                           jnp.float32(fz.offset_m), jnp.asarray(normals), jnp.asarray(spec(fz.material)))
        order.append((fz.distance_m, "fence", 0))

    leaves = None
    if scene.foliage is not None:
        leaves = _bake_leaves(scene, R, t, rays, f, bits)
        order += [(z, "leaf", k) for k, z in enumerate(scene.foliage.depths_m)]

    order.sort(key=lambda o: -o[0])
    model = SceneModel(
        target=target, target_depth=jnp.float32(tg.distance_m), ducts=ducts, backdrop=backdrop,
        backdrop_depth=backdrop_depth, ground=ground, ground_height=ground_height, leaves=leaves, fence=fence,
        sky=jnp.asarray(spec(scene.sky)), exposure=jnp.float32(scene.sensor.exposure),
        noise_std=jnp.float32(scene.sensor.noise_std), seed=jnp.asarray(scene.seed % (1 << 31), jnp.int32),
        channels=scene.channels, dtype=scene.sensor.dtype, bounded=tg.bounded,
        noisy=scene.sensor.noise_std > 0, occluder_order=tuple((kind, k) for _, kind, k in order),
    )
    return _calibrate(model, scene, intrinsics) if calibrate else (model, Calibration(1.0, math.nan, math.nan, 0))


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
        # Paint in decreasing rank so that each texel ends up with its lowest-rank (lowest u0) candidate.
        for rank in range(len(order) - 1, -1, -1):
            i = order[rank]
            poly = sc.leaf_polygon(cand["center"][i], cand["length"][i], cand["angle"][i], fol.leaf_aspect)
            sc._raster([poly], xs, ys, value=rank, image=layer)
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


# ------------------------------------------------------------------------------------------ simulate


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruth:
    """What a simulated recording really shows.

    Attributes:
        masks: (N, H, W) bool occluder masks, True = leaf or fence (the complement of alpha).
        depth: (N, H, W) float32 camera-frame depth of the surface each pixel sees (0 = nothing), metres.
        clean: (N, H, W, C) the views without occluders and noise, in the images' type.
        labels: (N, H, W) uint8 what each pixel sees (`LABELS`); clean_labels without occluders.
        reference: (H, W, C) the clean image of `reference_camera` (the centre camera unless told otherwise),
            the reference for SSIM / PSNR.
        reference_depth: (H, W) its depth; reference_labels: (H, W) its labels.
        reference_camera: the virtual camera of the reference (world origin looking along +z by default).
        target_distance: depth of the target (plane, or duct fronts), metres.
        calibration: the leaf presence threshold and the measured hidden fractions of the centre view.
        model: the baked scene, the geometry of every occluder (see `occluded`).
        scene: the scene description used (after overrides).
    """

    masks: np.ndarray
    depth: np.ndarray
    clean: np.ndarray
    labels: np.ndarray
    clean_labels: np.ndarray
    reference: np.ndarray
    reference_depth: np.ndarray
    reference_labels: np.ndarray
    reference_camera: Camera
    target_distance: float
    calibration: Calibration
    model: SceneModel
    scene: Scene

    @property
    def alpha(self) -> np.ndarray:
        """(N, H, W) float32 alpha: 1 keeps a pixel, 0 is an occluder."""
        return 1.0 - self.masks.astype(np.float32)

    def occluded(self, points_world, camera_centres) -> np.ndarray:
        """(N, P) bool: whether each camera centre (N, 3) sees each world point (P, 3) through an occluder."""
        return np.asarray(occluded(self.model, points_world, camera_centres))

    def occluder_layers(self) -> list[dict]:
        """The occluders as planes (far to near): kind, depth_m and their parameters."""
        out = []
        for kind, k in self.model.occluder_order:
            if kind == "fence":
                fz = self.scene.fence
                out.append({"kind": "fence", "depth_m": fz.distance_m, "orientation": fz.orientation,
                            "bar_width_m": fz.bar_width_m, "spacing_m": fz.spacing_m, "angle_deg": fz.angle_deg})
            else:
                out.append({"kind": "leaves", "depth_m": float(self.scene.foliage.depths_m[k]), "layer": k,
                            "probability": self.calibration.probability})
        return out

    def summary(self) -> dict:
        """JSON-ready numbers: target distance, densities, occluder layers, bands, sensor."""
        cal = self.calibration
        return {
            "scene": self.scene.name,
            "target_distance_m": self.target_distance,
            "target_kind": self.scene.target.kind,
            "density_requested": None if self.scene.foliage is None else self.scene.foliage.density,
            "density_measured": cal.density,
            "fence_fraction": cal.fence_fraction,
            "leaf_probability": cal.probability,
            "centre_target_pixels": cal.target_pixels,
            "occluder_layers": self.occluder_layers(),
            "bands": self.scene.bands,
            "sensor": dataclasses.asdict(self.scene.sensor),
            "labels": LABELS,
            "mask_values": "1 (255 in PNG) = occluder seen; alpha = 1 - mask",
            "depth": "camera-frame z of the surface seen, metres; 0 = nothing",
            "reference_T_world_camera": np.asarray(self.reference_camera.T_world_camera.as_matrix()).tolist(),
        }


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


def resolve_motion(motion, aperture: float, samples: int) -> Motion:
    """A Motion as given, a reference motion by name (`motion_by_name`), or a motion file (JSON / TOML)."""
    if isinstance(motion, Motion):
        return motion
    if isinstance(motion, str) and not Path(motion).is_file() and not os.path.splitext(motion)[1]:
        return motion_by_name(motion, aperture, samples)
    return load_motion_file(motion)


def simulate(
    scene: Scene | str | os.PathLike,
    motion: Motion | str | os.PathLike = "horizontal",
    *,
    samples: int = 30,
    aperture: float = 0.15,
    size: tuple[int, int] | None = None,
    fov_deg: float | None = None,
    seed: int | None = None,
    reference: Camera | None = None,
    with_masks: bool = False,
    chunk: int = 8,
    progress: bool = False,
) -> tuple[Recording, GroundTruth]:
    """Simulate a peering recording of a scene and its ground truth.

    The centre camera sits at the world origin looking along +z; the motion's poses `T_start_camera` are
    the views' `T_world_camera`.

    Args:
        scene: a Scene or a scene TOML file.
        motion: a Motion, a reference motion name (horizontal, vertical, diagonal, rotation), or a motion file
            (see `load_motion_file`; then `samples` and `aperture` are not used).
        samples, aperture: number of views and aperture (metres) of a named motion.
        size: (width, height) overriding the scene's camera; fov_deg: its horizontal field of view (degrees).
        seed: overrides the scene's seed.
        reference: the virtual camera of the clean reference (default: the centre camera).
        with_masks: also put the true alpha (1 - occluder mask) into the recording's masks.
        chunk: views rendered per call (a fixed size, so one compilation serves any number of views).
        progress: show a progress bar.

    Returns:
        (recording, truth): a Recording in the form real data takes, and its GroundTruth.
    """
    if not isinstance(scene, Scene):
        scene = sc.load_scene(scene)
    cam = scene.camera
    if size is not None:
        cam = dataclasses.replace(cam, width=int(size[0]), height=int(size[1]))
    if fov_deg is not None:
        cam = dataclasses.replace(cam, fov_deg=float(fov_deg))
    scene = scene.replace(camera=cam, **({} if seed is None else {"seed": int(seed)}))
    mot = resolve_motion(motion, aperture, samples)
    T_world_camera = mot.T_start_camera  # world = the centre camera's frame
    intr = pinhole_from_fov(cam.fov_deg, cam.width, cam.height)
    model, cal = build_scene_model(scene, intr, T_world_camera)
    views = _render_chunked(model, T_world_camera, intr, chunk, progress)
    n = mot.samples
    rec = Recording(
        images=views.image,
        rotation=np.asarray(T_world_camera.rotation, np.float64),
        translation=np.asarray(T_world_camera.translation, np.float64),
        fx=np.full(n, float(intr.fx)), fy=np.full(n, float(intr.fy)),
        cx=np.full(n, float(intr.cx)), cy=np.full(n, float(intr.cy)),
        masks=(1.0 - views.mask.astype(np.float32)) if with_masks else None,
        names=tuple(f"{scene.name}_{i:04d}" for i in range(n)),
        source=f"simulated:{scene.name}",
    )
    ref_cam = reference if reference is not None else Camera(intr, Pose.identity())
    ref, ref_depth, ref_labels = (np.asarray(a) for a in render_reference(model, ref_cam))
    truth = GroundTruth(views.mask, views.depth, views.clean, views.labels, views.clean_labels, ref, ref_depth,
                        ref_labels, ref_cam, scene.target_distance_m, cal, model, scene)
    return rec, truth


def _render_chunked(model, T_world_camera: Pose, intr: Intrinsics, chunk: int, progress: bool) -> Views:
    """Render all views in chunks of a fixed size; chunks go round-robin to the local devices (with several CPU
    devices, e.g. XLA_FLAGS=--xla_force_host_platform_device_count=2, they run in parallel)."""
    n = T_world_camera.batch_shape[0]
    chunk = max(1, min(int(chunk), n))
    R = np.asarray(T_world_camera.rotation, np.float32)
    t = np.asarray(T_world_camera.translation, np.float32)
    devices = jax.local_devices()
    models = [model] if len(devices) == 1 else [jax.device_put(model, dev) for dev in devices]
    starts = list(range(0, n, chunk))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(starts), desc="rendering", unit="chunk")
    pending, parts = [], []
    for c, s in enumerate(starts):
        idx = np.arange(s, s + chunk)
        take = np.minimum(idx, n - 1)  # pad the last chunk by repeating the last view (one compiled shape)
        k = c % len(models)
        args = (Pose(jnp.asarray(R[take]), jnp.asarray(t[take])), jnp.asarray(idx))
        if len(models) > 1:
            args = jax.device_put(args, devices[k])
        pending.append((s, render_views(models[k], args[0], intr, args[1])))  # dispatched asynchronously
        # Keep at most one chunk per device in flight; collect the oldest.
        while len(pending) > len(models) - 1 and pending:
            s0, out = pending.pop(0)
            parts.append([np.asarray(a)[: min(chunk, n - s0)] for a in out])
            if bar is not None:
                bar.update(1)
    for s0, out in pending:
        parts.append([np.asarray(a)[: min(chunk, n - s0)] for a in out])
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return Views(*(np.concatenate([p[i] for p in parts]) for i in range(len(Views._fields))))


def save_truth(truth: GroundTruth, directory: Path, names: tuple[str, ...]) -> None:
    """Write ground truth under `directory` (a folder being built atomically by the caller).

    Per-view files are named after the recording's image names, so that
    `load_recording(DIR, masks=DIR / "truth" / "alpha")` finds them.
    """
    from .._io.files import write_image

    directory.mkdir(parents=True, exist_ok=True)
    n = truth.masks.shape[0]
    if len(names) != n or len(set(names)) != n:
        raise ValueError(f"need {n} distinct image names for the truth files, got {len(set(names))}")
    for sub in ("masks", "alpha", "depth", "clean", "labels"):
        (directory / sub).mkdir()
    clean_suffix = ".png" if truth.clean.shape[-1] in (1, 3) and truth.clean.dtype != np.float32 else ".npy"
    if truth.clean.dtype == np.float32 and truth.clean.shape[-1] in (1, 3):
        clean_suffix = ".tiff"
    for i in range(n):
        stem = Path(names[i]).name
        m = truth.masks[i].astype(np.uint8)
        write_image(directory / "masks" / f"{stem}.png", m * 255)
        write_image(directory / "alpha" / f"{stem}.png", (1 - m) * 255)
        write_image(directory / "depth" / f"{stem}.tiff", truth.depth[i].astype(np.float32))
        write_image(directory / "clean" / f"{stem}{clean_suffix}", truth.clean[i])
        write_image(directory / "labels" / f"{stem}.png", truth.labels[i])
    write_image(directory / "reference.png", reference_png(truth.reference, truth.scene.sensor))
    np.save(directory / "reference.npy", truth.reference, allow_pickle=False)
    write_image(directory / "reference_depth.tiff", truth.reference_depth.astype(np.float32))
    write_image(directory / "reference_labels.png", truth.reference_labels)


def reference_png(image: np.ndarray, sensor: sc.Sensor) -> np.ndarray:
    """An 8-bit grey or RGB picture of an image (first three bands of RGBN; full scale -> 255)."""
    img = image[..., :3] if image.shape[-1] >= 3 else image[..., :1]
    if img.dtype == np.uint8:
        return img
    return np.round(np.clip(img.astype(np.float64) / sensor.full_scale, 0, 1) * 255).astype(np.uint8)
