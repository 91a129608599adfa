"""A height field: the world surface z = h(x, y) + offset over a regular grid of heights (a digital elevation
model), and its ray intersection.

Frames (docs/conventions.md, "Focal surfaces"): the grid lies in the world frame. `heights[row, col]` is the
world z of the grid point (x, y) = (origin[0] + col * spacing[0], origin[1] + row * spacing[1]); between grid
points z is interpolated bilinearly, outside the grid's hull there is no surface. The heights are world z
values, in whatever direction the recording's z points: in AOS recordings (F0) z points down (the cameras fly
at z of about -26 m over terrain near z = 0), so an elevation model (up) enters as minus its elevations
(`load_dem(..., negate=True)`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Float

from .._errors import SurfaceError
from .surfaces import Surface, register_surface_kind

__all__ = ["HeightField"]

_BIG = 1e30
_BISECTIONS = 14  # halve the bracket of the first sign change (one march step) 14 times
_SECANTS = 3  # then regula falsi steps inside it


class HeightField(Surface):
    """The world surface z = h(x, y) + `offset`, h bilinear between the grid points of `heights`.

    Attributes:
        heights: (rows, cols) world z (m) of the grid points, rows and cols >= 2, finite.
        origin: (2,) world (x, y) (m) of the grid point heights[0, 0].
        spacing: (2,) metres from one column to the next along world x, and from one row to the next along
            world y; either may be negative (a north-up GeoTIFF whose y points north has spacing[1] < 0).
        offset: () metres added to every height (the parameter a focal stack or the autofocus moves).
        frame: always "world".

    A ray meets the field at its first crossing of the surface in front of the camera: the ray is marched over
    the part of it above the grid's footprint and inside the heights' range in steps of at most half a grid
    spacing (along x, y), the first step whose end lies on the other side of the surface is bisected and
    refined by regula falsi. A feature narrower than half a grid step along the ray can be stepped over. Rays
    that never meet it (outside the footprint, above or below every height, behind the camera) give weight 0.
    The hit is differentiable in `offset`, the heights and the ray where the surface is smooth (the derivative
    of the root by the implicit function theorem, zero for a ray that grazes the surface).
    """

    heights: Float[ArrayLike, "*batch rows cols"]
    origin: Float[ArrayLike, "*batch 2"]
    spacing: Float[ArrayLike, "*batch 2"]
    offset: Float[ArrayLike, "*batch"]
    frame: str = eqx.field(static=True, default="world")

    # Rank of each parameter of one field (`peeropt._integrate.api` tells one field from a stack by these).
    PARAMETER_RANKS = {"heights": 2, "origin": 1, "spacing": 1, "offset": 0}

    def __check_init__(self):
        if self.frame != "world":
            raise SurfaceError(f"a HeightField lies in the world frame, got frame '{self.frame}'")

    @staticmethod
    def create(heights, origin, spacing, *, offset=0.0) -> HeightField:
        """A field from array-likes: `spacing` a number (square grid, rows along +y) or (dx, dy)."""
        h = jnp.asarray(heights, jnp.float32)
        sp = np.broadcast_to(np.asarray(spacing, np.float64), (2,))
        return HeightField(h, jnp.asarray(origin, jnp.float32).reshape(2), jnp.asarray(sp, jnp.float32),
                           jnp.asarray(offset, jnp.float32))

    def with_offset(self, offset) -> HeightField:
        """The same grid at another offset (m)."""
        return eqx.tree_at(lambda s: s.offset, self, jnp.asarray(offset, jnp.result_type(self.offset)))

    def height(self, x: Float[ArrayLike, "*p"], y: Float[ArrayLike, "*p"]) -> Float[Array, "*p"]:
        """World z of the surface (offset included) at world (x, y), bilinear; clamped to the grid's edge."""
        rows, cols = jnp.shape(self.heights)[-2:]
        h = jnp.asarray(self.heights)
        c = jnp.clip((x - self.origin[0]) / self.spacing[0], 0.0, cols - 1.0)
        r = jnp.clip((y - self.origin[1]) / self.spacing[1], 0.0, rows - 1.0)
        c0 = jnp.clip(jnp.floor(lax.stop_gradient(c)), 0, cols - 2).astype(jnp.int32)
        r0 = jnp.clip(jnp.floor(lax.stop_gradient(r)), 0, rows - 2).astype(jnp.int32)
        a, b = c - c0, r - r0
        top = h[r0, c0] * (1.0 - a) + h[r0, c0 + 1] * a
        bottom = h[r0 + 1, c0] * (1.0 - a) + h[r0 + 1, c0 + 1] * a
        return top * (1.0 - b) + bottom * b + self.offset

    def march_steps(self) -> int:
        """Steps of the march over a ray's segment: two per grid cell along the grid's diagonal (static)."""
        rows, cols = jnp.shape(self.heights)[-2:]
        return 2 * math.ceil(math.hypot(rows - 1, cols - 1)) + 2

    def intersect(self, origin, direction):
        o = jnp.broadcast_to(origin, jnp.shape(direction)).astype(jnp.result_type(direction))
        d = jnp.asarray(direction)
        fixed = jax.tree.map(lax.stop_gradient, self)
        t_root, hit = _first_root(fixed, lax.stop_gradient(o), lax.stop_gradient(d))
        # The root as a function of the parameters and the ray: one Newton step from the (constant) root, whose
        # derivative is the implicit function theorem's -dg/dtheta / (dg/dt). No step where g barely changes
        # along the ray (grazing): there the root moves without bound and keeps no derivative.
        g = lambda t: _gap(self, o, d, t)  # noqa: E731
        slope = lax.stop_gradient(jax.jvp(lambda t: _gap(fixed, o, d, t), (t_root,), (jnp.ones_like(t_root),))[1])
        scale = jnp.linalg.norm(lax.stop_gradient(d), axis=-1)
        steep = jnp.abs(slope) > 1e-6 * scale
        t = t_root - jnp.where(steep & hit, g(t_root) / jnp.where(steep, slope, 1.0), 0.0)
        return jnp.where(hit, t, 0.0), hit

    def validate(self):
        h = np.asarray(self.heights)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise SurfaceError(f"HeightField: heights must be a (rows, cols) grid of at least 2 x 2, got shape "
                               f"{h.shape}")
        bad = ~np.isfinite(h)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise SurfaceError(f"HeightField: {int(bad.sum())} heights are not finite (the first at row {r}, "
                               f"column {c})")
        sp = np.asarray(self.spacing, np.float64)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp == 0):
            raise SurfaceError(f"HeightField: spacing must be two finite non-zero lengths (m), got {sp.tolist()}")
        for name in ("origin", "offset"):
            if not np.all(np.isfinite(np.asarray(getattr(self, name)))):
                raise SurfaceError(f"HeightField: {name} = {np.asarray(getattr(self, name)).tolist()} is not finite")

    def parameters(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in ("heights", "origin", "spacing", "offset")}


register_surface_kind("height-field", HeightField)


def _gap(field: HeightField, o, d, t):
    """g(t) = ray z - surface z at the ray point o + t d (sign: which side of the surface the point is on)."""
    p = o + d * t[..., None]
    return p[..., 2] - field.height(p[..., 0], p[..., 1])


def _slab(o, d, lo, hi):
    """Parameter interval (t_in, t_out) where o + t d has its coordinate in [lo, hi] (empty: t_in > t_out)."""
    moving = jnp.abs(d) > 1e-12
    ds = jnp.where(moving, d, 1.0)
    ta, tb = (lo - o) / ds, (hi - o) / ds
    inside = (o >= lo) & (o <= hi)
    t_in = jnp.where(moving, jnp.minimum(ta, tb), jnp.where(inside, -_BIG, _BIG))
    t_out = jnp.where(moving, jnp.maximum(ta, tb), jnp.where(inside, _BIG, -_BIG))
    return t_in, t_out


def _segment(field: HeightField, o, d):
    """(t0, t1, valid): the part of each ray in front of the camera above the footprint and inside the z range."""
    rows, cols = jnp.shape(field.heights)[-2:]
    ends_x = field.origin[0] + jnp.stack([0.0, (cols - 1) * field.spacing[0]])
    ends_y = field.origin[1] + jnp.stack([0.0, (rows - 1) * field.spacing[1]])
    zmin, zmax = jnp.min(field.heights) + field.offset, jnp.max(field.heights) + field.offset
    pad = 1e-3 * (1.0 + zmax - zmin) + 1e-4 * (jnp.abs(zmin) + jnp.abs(zmax))
    spans = [(jnp.min(ends_x), jnp.max(ends_x)), (jnp.min(ends_y), jnp.max(ends_y)), (zmin - pad, zmax + pad)]
    t0, t1 = jnp.zeros(o.shape[:-1], o.dtype), jnp.full(o.shape[:-1], _BIG, o.dtype)
    for k, (lo, hi) in enumerate(spans):
        a, b = _slab(o[..., k], d[..., k], lo, hi)
        t0, t1 = jnp.maximum(t0, a), jnp.minimum(t1, b)
    valid = t1 > t0
    return t0, jnp.where(valid, t1, t0 + 1.0), valid


def _first_root(field: HeightField, o, d):
    """(t, hit): the first sign change of `_gap` along each ray's segment, bracketed and refined (no gradient)."""
    t0, t1, valid = _segment(field, o, d)
    n = field.march_steps()
    step = (t1 - t0) / n
    g0 = _gap(field, o, d, t0)

    def march(carry, k):
        found, ta, tb, ga, gb, g_prev = carry
        tk = t0 + step * k
        gk = _gap(field, o, d, tk)
        new = ~found & ((gk > 0) != (g_prev > 0))
        return (found | new, jnp.where(new, tk - step, ta), jnp.where(new, tk, tb), jnp.where(new, g_prev, ga),
                jnp.where(new, gk, gb), gk), None

    init = (jnp.zeros(t0.shape, bool), t0, t1, g0, g0, g0)
    (found, ta, tb, ga, gb, _), _ = lax.scan(march, init, jnp.arange(1, n + 1, dtype=t0.dtype))

    def keep(bracket, tm):
        ta, tb, ga, gb = bracket
        gm = _gap(field, o, d, tm)
        same = (gm > 0) == (ga > 0)
        return jnp.where(same, tm, ta), jnp.where(same, tb, tm), jnp.where(same, gm, ga), jnp.where(same, gb, gm)

    def secant(bracket):
        ta, tb, ga, gb = bracket
        den = jnp.where(jnp.abs(gb - ga) > 0, gb - ga, 1.0)
        tm = jnp.where(jnp.abs(gb - ga) > 0, ta - ga * (tb - ta) / den, 0.5 * (ta + tb))
        return jnp.clip(tm, jnp.minimum(ta, tb), jnp.maximum(ta, tb))

    # Loops, not unrolled steps: XLA's compile time grows much faster than linearly in chained gathers.
    bracket = lax.fori_loop(0, _BISECTIONS, lambda _, b: keep(b, 0.5 * (b[0] + b[1])), (ta, tb, ga, gb))
    bracket = lax.fori_loop(0, _SECANTS, lambda _, b: keep(b, secant(b)), bracket)
    t = secant(bracket)
    hit = valid & found & (t > 0)
    return jnp.where(hit, t, 0.0), hit
