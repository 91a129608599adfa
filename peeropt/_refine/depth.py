"""The view's depth map for pose refinement without occluder masks (`RefinePosesOptions.depth = "sweep"`).

Why: on one focal surface the views agree only on what lies on it. Without masks, occluders in front of the
target (leaves at a third of its distance covering half of every view) are a consistent alternative
alignment: the solver moves the cameras until the leaves line up on the target plane, and the pose error grows
(the simulated scenes of docs/refine_poses.md: median RMS translation error -29 % with the surface alone). With
each view pixel at its own depth, the leaves agree on their own depths when the poses are right, and nothing
rewards moving them.

How: once per level, with the level's images sampled through the current corrections, a sweep of
fronto-parallel view planes between `near` and `far` (fractions of the surface's depth at the view's centre,
`depth_range`), `depth_step_px` pixels of disparity across the aperture apart at the level's resolution. For
every plane and view pixel the cost is the *tight spread* of the views' samples (the smallest range of half of
the valid ones: behind an occluder the views that see the target agree), averaged over 5 x 5 pixels. A pixel
takes the best plane's depth only where that plane's cost is below `depth_margin` x the cost on the surface
itself; elsewhere (texture-less pixels, the target) it stays on the surface, which the refinement was asked to
focus. At most `MAX_VIEWS` images (evenly spaced, the view's own kept) are compared, so the sweep's cost does
not grow with the recording.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._autofocus.layers import aggregate_spreads, sweep_views, tight_spread
from .._geometry.cameras import Intrinsics
from .objective import Level, sample_views

__all__ = ["SWEEP_FRACTION", "SWEEP_WINDOW", "MAX_PLANES", "GAP_PX", "MAX_VIEWS", "plane_depths", "depth_points"]

SWEEP_FRACTION = 0.5  # the tight spread covers this fraction of a pixel's valid samples
SWEEP_WINDOW = 5  # the costs are averaged over windows of this many pixels square
MAX_PLANES = 192  # at most this many sweep planes per level
GAP_PX = 2.0  # the sweep's far end lies this many pixels of disparity (at the level) in front of the surface
MAX_VIEWS = 30  # images compared by the sweep (evenly spaced over the recording, the view's own kept)


def plane_depths(f_aperture: float, near: float, far: float, step_px: float) -> np.ndarray:
    """Depths (K,) of the sweep planes, near to far, evenly spaced in inverse depth from 1 / near to 1 / far,
    `step_px` pixels of disparity across the aperture apart (`f_aperture`: the level's focal length in pixels
    times the aperture in metres; at least 2 planes, at most `MAX_PLANES`)."""
    span = f_aperture * (1.0 / near - 1.0 / far)
    k = int(min(MAX_PLANES, max(2, math.ceil(span / step_px) + 1)))
    return 1.0 / np.linspace(1.0 / near, 1.0 / far, k)


def _subset(level: Level, z, use):
    """The level and corrections of the images `use` only."""
    pick = lambda x: None if x is None else x[use]  # noqa: E731
    return level._replace(images=level.images[use], alpha=pick(level.alpha), A=level.A[use], b=level.b[use],
                          K=level.K[use]), z[use]


@eqx.filter_jit
def _costs(z, bound, level: Level, pts, hit, depths):
    """Tight spreads (K, h, w) on the fronto-parallel planes at `depths` (K,) and (h, w) on the surface points."""
    fx, fy, cx, cy = (level.view[k] for k in range(4))
    rays = Intrinsics(fx, fy, cx, cy, level.width, level.height).rays(dtype=jnp.float32)
    everywhere = jnp.ones(rays.shape[:2], bool)

    def spread(p, h):
        v, w = sample_views(z, bound, level, p, h)
        ok = w >= 0.5
        return tight_spread(v / jnp.where(ok, w, 1.0), ok, SWEEP_FRACTION)

    def one(d):
        p = rays * d
        return spread((p[..., 0], p[..., 1], p[..., 2]), everywhere)

    return lax.map(one, depths), jnp.where(hit, spread(pts, hit), jnp.nan)


def depth_points(z, bound, level: Level, pts, hit, view: int, aperture: float, depth_range: tuple[float, float],
                 step_px: float, margin: float):
    """View-frame points ((h, w) X, Y, Z), hit (h, w) and the fraction of the surface's pixels moved off it: each
    view pixel at the depth of the sweep plane that fits it best, where that fits better than the surface by
    `margin` (module docstring), else at its point on the surface.

    `pts`, `hit`: the surface's view points; `z` (N, 6) the current corrections; `view` the view image's index
    (its image is among those compared); `aperture`: the largest distance between two camera centres across
    the view's axis (metres, `_autofocus.geometry.sweep_geometry`); `depth_range`: the sweep's near and far end
    as fractions of the surface's depth at the view's centre pixel."""
    Z = np.asarray(pts[2])
    h, w = Z.shape
    ok = np.asarray(hit)
    centre = float(Z[h // 2, w // 2] if ok[h // 2, w // 2] else np.median(Z[ok]))
    near, far = float(depth_range[0]) * centre, float(depth_range[1]) * centre
    # The far end stays GAP_PX of disparity in front of the surface: a plane that close could take up what a
    # residual pose error leaves misaligned on the surface (a depth that explains away the error).
    fx, fy, cx, cy = (float(v) for v in np.asarray(level.view))
    fA = fx * float(aperture)
    if fA > 0:
        far = min(far, 1.0 / (1.0 / centre + GAP_PX / fA))
    if far <= near:
        return pts, hit, 0.0
    depths = plane_depths(fA, near, far, step_px)
    use = sweep_views(int(level.images.shape[0]), view, MAX_VIEWS)
    sub, zs = _subset(level, jnp.asarray(z, jnp.float32), jnp.asarray(use))
    planes, on_surface = _costs(zs, bound, sub, pts, hit, jnp.asarray(depths, jnp.float32))
    planes = aggregate_spreads(np.asarray(planes, np.float32), SWEEP_WINDOW)
    on_surface = aggregate_spreads(np.asarray(on_surface, np.float32)[None], SWEEP_WINDOW)[0]
    filled = np.where(np.isfinite(planes), planes, np.inf)
    best = np.argmin(filled, axis=0)
    cost = np.take_along_axis(filled, best[None], 0)[0]
    surface_cost = np.where(np.isfinite(on_surface), on_surface, np.inf)
    # A pixel leaves the surface where a plane fits it better by the margin, relatively and by at least the
    # margin's share of the surface's median cost: texture-less pixels (tiny costs everywhere) stay.
    scored = ok & np.isfinite(surface_cost)
    typical = float(np.median(surface_cost[scored])) if scored.any() else 0.0
    with np.errstate(invalid="ignore"):  # inf - inf where nothing fits: no gain there
        gain = np.where(np.isfinite(cost), surface_cost - cost, 0.0)
    moved = ok & np.isfinite(cost) & (cost < margin * surface_cost) & (gain > (1.0 - margin) * typical)
    d = depths[best].astype(np.float32)
    # The moved pixels' rays, as `Intrinsics.rays` makes them but in float64 on the host (float32 rays move single
    # runs of the simulated set by up to 0.1 cm: the solves are that sensitive to rounding).
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    X = np.where(moved, (u - cx) / fx * d, np.asarray(pts[0]))
    Y = np.where(moved, (v - cy) / fy * d, np.asarray(pts[1]))
    Zn = np.where(moved, d, Z)
    frac = float(moved.sum() / max(int(ok.sum()), 1))
    return (jnp.asarray(X, jnp.float32), jnp.asarray(Y, jnp.float32), jnp.asarray(Zn, jnp.float32)), hit, frac
