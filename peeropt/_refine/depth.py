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
not grow with the recording. On the CPU the planes' spreads come from the layers search's numba kernel
(`spread_cpu.plane_spreads`, with the corrected cameras' plane maps), elsewhere from the XLA sampler.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._autofocus.layers import aggregate_spreads, spread_method, sweep_views, tight_spread
from .._geometry.cameras import Intrinsics
from .objective import Level, sample_views

__all__ = ["SWEEP_FRACTION", "SWEEP_WINDOW", "MAX_PLANES", "GAP_PX", "MAX_VIEWS", "plane_depths", "plane_maps_np",
           "depth_points"]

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


@eqx.filter_jit
def _subset(level: Level, z, use):
    """The level and corrections of the images `use` only (one program per level shape, not one per gather)."""
    pick = lambda x: None if x is None else x[use]  # noqa: E731
    return level._replace(images=level.images[use], alpha=pick(level.alpha), A=level.A[use], b=level.b[use],
                          K=level.K[use]), z[use]


@eqx.filter_jit
def _spread(z, bound, level: Level, pts, hit):
    """Tight spreads (h, w) of the views' samples at the view-frame points (NaN where fewer than 3 are valid)."""
    v, w = sample_views(z, bound, level, pts, hit)
    ok = w >= 0.5
    return tight_spread(v / jnp.where(ok, w, 1.0), ok, SWEEP_FRACTION)


@eqx.filter_jit
def _plane_costs_xla(z, bound, level: Level, depths):
    """Tight spreads (K, h, w) on the fronto-parallel view planes at `depths` (K,) (the XLA path)."""
    fx, fy, cx, cy = (level.view[k] for k in range(4))
    rays = Intrinsics(fx, fy, cx, cy, level.width, level.height).rays(dtype=jnp.float32)
    everywhere = jnp.ones(rays.shape[:2], bool)

    def one(d):
        p = rays * d
        return _spread(z, bound, level, (p[..., 0], p[..., 1], p[..., 2]), everywhere)

    return lax.map(one, depths)


def plane_maps_np(z, bound, level: Level, depths) -> np.ndarray:
    """(K, N, 4, 3) float32 plane maps (`xla.plane_maps_np`: rows x, y, z, front on view pixels (u, v, 1)) of every
    image under the corrections of z (N, 6) for the fronto-parallel view planes at `depths` (K,), in float64 on
    the host. Image i sees the view point X at `K_i E_i^T (A_i X + b_i - t_i)` (`objective._sample_one`): in the
    view frame (the view at the origin, unrotated) that is a camera with rotation `A_i^T E_i` and centre
    `-A_i^T (b_i - t_i)`."""
    from .._integrate.xla import pinhole_np
    from .._integrate.xla import plane_maps_np as maps_of
    from .corrections import rodrigues_np

    corr = np.asarray(bound, np.float64) * np.tanh(np.asarray(z, np.float64))
    At = np.swapaxes(np.asarray(level.A, np.float64), -1, -2)
    R = At @ rodrigues_np(corr[:, 3:])
    t = -np.einsum("nij,nj->ni", At, np.asarray(level.b, np.float64) - corr[:, :3])
    k = np.asarray(level.K, np.float64)
    K = pinhole_np(k[:, 0], k[:, 1], k[:, 2], k[:, 3])
    fx, fy, cx, cy = (float(v) for v in np.asarray(level.view))
    Kv = pinhole_np(fx, fy, cx, cy)
    n = np.array([0.0, 0.0, 1.0])
    return np.stack([maps_of(K, R, t, Kv, np.eye(3), np.zeros(3), n, float(d))
                     for d in np.asarray(depths, np.float64)]).astype(np.float32)


def _plane_costs_cpu(z, bound, level: Level, depths, batch: int = 16) -> np.ndarray:
    """`_plane_costs_xla` by the layers search's numba kernel (`spread_cpu.plane_spreads`), `batch` planes at a
    time: on the CPU XLA's gathers are slow."""
    from .._autofocus.spread_cpu import plane_spreads

    values = np.asarray(level.images)[..., 0]
    alpha = None if level.alpha is None else np.asarray(level.alpha)
    maps = plane_maps_np(z, bound, level, depths)
    out = []
    for k in range(0, len(maps), batch):
        m = maps[k:k + batch]
        hit = np.ones((len(m), level.height, level.width), bool)  # every view ray meets Z = d > 0
        out.append(plane_spreads(values, alpha, m, hit, level.width, level.height, SWEEP_FRACTION))
    return np.concatenate(out)


def depth_points(z, bound, level: Level, pts, hit, view: int, aperture: float, depth_range: tuple[float, float],
                 step_px: float, margin: float, method: str | None = None):
    """View-frame points ((h, w) X, Y, Z), hit (h, w) and the fraction of the surface's pixels moved off it: each
    view pixel at the depth of the sweep plane that fits it best, where that fits better than the surface by
    `margin` (module docstring), else at its point on the surface.

    `pts`, `hit`: the surface's view points; `z` (N, 6) the current corrections; `view` the view image's index
    (its image is among those compared); `aperture`: the largest distance between two camera centres across
    the view's axis (metres, `_autofocus.geometry.sweep_geometry`); `depth_range`: the sweep's near and far end
    as fractions of the surface's depth at the view's centre pixel; `method`: the sweep planes' path, "cpu"
    (the layers search's numba kernel), "xla", or None (`layers.spread_method`: "cpu" where JAX runs on the CPU
    and numba is installed)."""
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
    if spread_method(method) == "cpu":
        planes = _plane_costs_cpu(np.asarray(zs), bound, sub, depths)
    else:
        planes = _plane_costs_xla(zs, bound, sub, jnp.asarray(depths, jnp.float32))
    on_surface = jnp.where(hit, _spread(zs, bound, sub, pts, hit), jnp.nan)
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
