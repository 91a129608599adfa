"""Ray tracing of a baked scene (`peeropt._scenes.baked.SceneModel`): texture lookups, ray-plane and ray-cylinder
intersections, analytic fence bars, the background and the occluders a ray meets (`_trace`), and exact
line-of-sight tests against the occluders (`occluded`).

Convention: world = the centre camera's frame (OpenCV axes, metres); rays are unit directions in that frame.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .baked import (
    _BACKDROP,
    _FENCE,
    _GROUND,
    _LEAF,
    _LIGHT,
    _NO_LEAF,
    _TARGET,
    FenceModel,
    LeafLayers,
    SceneModel,
    SurfaceTexture,
)

__all__ = ["occluded"]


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
