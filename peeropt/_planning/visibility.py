"""Visibility of a target behind occluders: exact measures, a smooth surrogate and the statistical model.

Three sources of the same measures:
  - known occluders (a procedural scene's `SceneModel`): line-of-sight tests between target points and camera
    centres (`visibility_matrix`), exact;
  - a soft occupancy field (`OccupancyField`): each occluder layer rasterised and blurred, sampled where the
    ray crosses it; visibility = product over layers of (1 - occupancy), smooth in the camera centres, for
    gradient-based planning;
  - occlusion masks of a recording (VDVI, depth or mask files): per-view alpha reprojected onto the focal
    surface by the integrator; the integral of alpha is the visible fraction (`recording_visibility`).

The statistical model (`effective_views`, `visibility_variance`): with occluders of density D, each view sees a
target point with probability 1 - D, so the expected visible fraction is 1 - D for any number of views N; across
target points its variance is D (1 - D) / N_eff, N_eff = min(N, 1 + A (1 - z_o / z_f) / s): a camera shift A
moves an occluder at z_o across the ray to a point at z_f by A (1 - z_o / z_f) on the occluder plane, so views
are independent only once that shift exceeds the occluder size s. `visibility_variance_boolean` is the exact
variance for a Boolean model of squares (the reference the simple formula is checked against).

Convention (docs/conventions.md): world = the centre camera's frame for procedural scenes (OpenCV axes,
metres); poses `T_world_camera`; alpha 1 = keep, 0 = occluder.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._geometry.cameras import Camera, Intrinsics, Pose, matmul

__all__ = [
    "TargetPoints",
    "VisibilityStats",
    "OccupancyField",
    "target_points",
    "in_frustum",
    "visibility_matrix",
    "visibility_stats",
    "occupancy_field",
    "soft_visibility",
    "expected_visible_fraction",
    "effective_views",
    "visibility_variance",
    "visibility_variance_boolean",
    "monte_carlo_visibility",
    "recording_visibility",
    "mask_occupancy",
]


class TargetPoints(eqx.Module):
    """World points on the focal surface whose visibility is measured, one per pixel of a small view.

    Attributes:
        points_world: (P, 3) points, P = h * w, row-major over the view's pixels.
        weight: (P,) 1 where the point lies on the target (not sky, not beyond a bounded target), else 0.
        shape: (h, w) of the pixel grid (static).
    """

    points_world: Float[Array, "p 3"]
    weight: Float[Array, " p"]
    shape: tuple[int, int] = eqx.field(static=True)


class VisibilityStats(NamedTuple):
    """Visibility measures over weighted target points.

    Attributes:
        per_point: (P,) fraction of the views that see each point unoccluded.
        seen_fraction: fraction of target points seen by at least `k` views (k = 1 unless told).
        mean: mean of per_point over the target.
        std: standard deviation of per_point over the target (the spread; low = even integral contrast).
    """

    per_point: Float[Array, " p"]
    seen_fraction: Float[Array, ""]
    mean: Float[Array, ""]
    std: Float[Array, ""]


def target_points(
    focal_distance: float,
    intrinsics: Intrinsics,
    *,
    grid: tuple[int, int] = (64, 48),
    T_world_view: Pose | None = None,
    model=None,
    crop: float = 1.0,
) -> TargetPoints:
    """Points where the rays of a (grid[0] x grid[1]) version of a view meet the plane at `focal_distance`.

    Args:
        focal_distance: depth (m) of the fronto-parallel focal plane in the view frame.
        intrinsics: the view's intrinsics (resized to `grid`, same field of view).
        grid: (width, height) of the point grid.
        T_world_view: the view's pose (default identity: the centre camera of a procedural scene).
        model: optional `SceneModel`; when given, points whose clean ray does not end on the target get
            weight 0 (sky, ground, backdrop around a bounded target).
        crop: the grid spans this central fraction of the view's width and height (a region of interest that
            slightly shifted or turned views still frame, so visibility measures occlusion, not framing).
    """
    from .._scenes.render import LABELS, render_reference

    small = intrinsics.resized(int(grid[0]), int(grid[1]))
    if crop != 1.0:
        small = Intrinsics(small.fx / crop, small.fy / crop, small.cx, small.cy, small.width, small.height)
    T = Pose.identity() if T_world_view is None else T_world_view
    rays = small.rays(jnp.float32).reshape(-1, 3)
    pts = T.apply(rays * float(focal_distance))
    if model is None:
        weight = jnp.ones(pts.shape[0], jnp.float32)
    else:
        _, _, labels = render_reference(model, Camera(small, T))
        weight = (labels.reshape(-1) == LABELS["target"]).astype(jnp.float32)
    return TargetPoints(pts, weight, (int(grid[1]), int(grid[0])))


@jax.jit
def in_frustum(intrinsics: Intrinsics, T_world_camera: Pose, points_world: Float[Array, "p 3"]) -> Bool[Array, "n p"]:
    """(N, P) whether each camera (poses (N,), shared intrinsics) images each point inside its pixel hull."""

    def one(R, t):
        uv, front = intrinsics.project(matmul(points_world - t[None, :], R))
        return (front & (uv[:, 0] >= 0) & (uv[:, 0] <= intrinsics.width - 1) & (uv[:, 1] >= 0)
                & (uv[:, 1] <= intrinsics.height - 1))

    return jax.vmap(one)(T_world_camera.rotation, T_world_camera.translation)


def visibility_matrix(model, points_world, T_world_camera: Pose, intrinsics: Intrinsics | None = None,
                      *, chunk: int = 64) -> Bool[Array, "n p"]:
    """(N, P) True where camera n sees point p unoccluded (and inside its image when `intrinsics` is given).

    Exact line-of-sight tests against the scene's occluders (`peeropt._scenes.render.occluded`), in chunks of `chunk`
    cameras, the last one padded (a fixed shape, so one compilation serves any N).
    """
    from .._scenes.render import occluded

    pts = jnp.asarray(points_world, jnp.float32)
    centres = np.asarray(T_world_camera.translation, np.float32).reshape(-1, 3)
    n = centres.shape[0]
    chunk = max(1, int(chunk))
    out = []
    for s in range(0, n, chunk):
        take = np.minimum(np.arange(s, s + chunk), n - 1)
        out.append(np.asarray(occluded(model, pts, jnp.asarray(centres[take])))[: min(chunk, n - s)])
    vis = ~np.concatenate(out)
    if intrinsics is not None:
        vis &= np.asarray(in_frustum(intrinsics, T_world_camera, pts))
    return jnp.asarray(vis)


def visibility_stats(visible: Bool[ArrayLike, "n p"] | Float[ArrayLike, "n p"],
                     weight: Float[ArrayLike, " p"] | None = None, *, k: int = 1,
                     prior_counts: Float[ArrayLike, " p"] | None = None, prior_views: int = 0,
                     framed: Bool[ArrayLike, "n p"] | Float[ArrayLike, "n p"] | None = None,
                     prior_framed: Float[ArrayLike, " p"] | None = None) -> VisibilityStats:
    """Measures of an (N, P) visibility matrix (bool or soft in [0, 1]) over points weighted by `weight`.

    Without `framed`, a point's visibility is its count of seeing views over all N views (a view that does
    not frame the point counts as not seeing it). With `framed` (N, P): whether each view images each point
    at all, the visibility is the count over the views that frame the point, as in an integral, which
    averages each pixel over the views covering it; so framing (a turned or shifted view losing the point)
    is not mistaken for occlusion. A point no view frames has visibility 0.

    `prior_counts` (P,) / `prior_views` add views seen before (a first scan) to the counts; with `framed`,
    `prior_framed` (P,) is the first scan's count of views framing each point (default `prior_views`).
    Jit-able.
    """
    v = jnp.asarray(visible, jnp.float32)
    w = jnp.ones(v.shape[1], jnp.float32) if weight is None else jnp.asarray(weight, jnp.float32)
    counts = v.sum(0) + (0.0 if prior_counts is None else prior_counts)
    if framed is None:
        per_point = counts / jnp.maximum(v.shape[0] + prior_views, 1)
    else:
        frames = jnp.asarray(framed, jnp.float32).sum(0)
        frames = frames + (float(prior_views) if prior_framed is None else prior_framed)
        per_point = counts / jnp.maximum(frames, 1.0)
    wsum = jnp.maximum(w.sum(), 1e-12)
    mean = (w * per_point).sum() / wsum
    var = (w * (per_point - mean) ** 2).sum() / wsum
    seen = (w * (counts >= k - 0.5)).sum() / wsum
    # sqrt'(0) is infinite: keep the gradient finite when every point has the same visibility.
    std = jnp.sqrt(jnp.where(var > 1e-12, var, 1e-12))
    return VisibilityStats(per_point, seen, mean, std)


# ------------------------------------------------------------------------------------- soft occupancy


class OccupancyField(eqx.Module):
    """Occluder layers as blurred occupancy rasters in fronto-parallel planes z = depth (world frame).

    Texel (row j, column i) of layer k is centred at origin[k] + (i, j) * texel[k]; outside a raster the
    occupancy is 0.
    """

    occupancy: Float[Array, "k h w"]
    origin: Float[Array, "k 2"]
    texel: Float[Array, " k"]
    depth: Float[Array, " k"]


def _bilinear(img, fx, fy):
    h, w = img.shape
    inside = (fx >= 0) & (fx <= w - 1) & (fy >= 0) & (fy <= h - 1)
    fx = jnp.clip(fx, 0.0, w - 1.001)
    fy = jnp.clip(fy, 0.0, h - 1.001)
    x0, y0 = jnp.floor(fx), jnp.floor(fy)
    ax, ay = fx - x0, fy - y0
    i, j = x0.astype(jnp.int32), y0.astype(jnp.int32)
    g = lambda jj, ii: img[jj, ii]
    top = g(j, i) * (1 - ax) + g(j, i + 1) * ax
    bot = g(j + 1, i) * (1 - ax) + g(j + 1, i + 1) * ax
    return jnp.where(inside, top * (1 - ay) + bot * ay, 0.0)


def soft_visibility(field: OccupancyField, points_world: Float[Array, "p 3"],
                    centres: Float[Array, "n 3"]) -> Float[Array, "n p"]:
    """(N, P) smooth visibility: product over layers between camera and point of (1 - occupancy) at the
    crossing. Differentiable in `centres` (and the field). Jit-able."""

    def one(c):
        dz = points_world[:, 2] - c[2]
        ok = jnp.abs(dz) > 1e-9

        def layer(vis, k):  # a scan over the layers: one traced layer, so compilation does not grow with them
            occupancy, origin, texel, depth = k
            # Double where: a point level with the camera has no crossing (and no NaN gradient).
            s = (depth - c[2]) / jnp.where(ok, dz, 1.0)
            between = ok & (s > 0) & (s < 1)
            x = c[0] + s * (points_world[:, 0] - c[0])
            y = c[1] + s * (points_world[:, 1] - c[1])
            occ = _bilinear(occupancy, (x - origin[0]) / texel, (y - origin[1]) / texel)
            return vis * (1.0 - jnp.where(between, occ, 0.0)), None

        vis0 = jnp.ones(points_world.shape[0], points_world.dtype)
        return jax.lax.scan(layer, vis0, (field.occupancy, field.origin, field.texel, field.depth))[0]

    return jax.vmap(one)(centres)


def _occupancy_at(model, xy, z, eps=1e-3):
    """Hard occupancy (M,) of the occluder layer at depth z at points xy (M, 2): a tiny segment through it."""
    from .._scenes.render import occluded

    a = jnp.concatenate([xy, jnp.full((xy.shape[0], 1), z - eps)], 1)
    b = jnp.concatenate([xy, jnp.full((xy.shape[0], 1), z + eps)], 1)
    return jax.vmap(lambda c, p: occluded(model, p[None], c[None])[0, 0])(a, b)


def occupancy_field(model, extent: tuple[float, float, float, float], *, texel: float = 0.005,
                    blur: float = 0.01, depth_scale: bool = True) -> OccupancyField:
    """Rasterise a scene's occluder layers and blur them (Gaussian, standard deviation `blur` metres).

    Args:
        model: a `SceneModel` (`peeropt._scenes.render.build_scene_model`), calibrated.
        extent: (x0, x1, y0, y1) in metres covered at the target's depth ratio 1 (the ray footprint of the
            target grid on the nearest layer is smaller; each layer gets this rectangle scaled by depth when
            `depth_scale`, plus 0.3 m of margin for camera motion).
        texel: raster spacing (m) at depth 1 (scaled by depth when `depth_scale`).
        blur: Gaussian blur (m) at depth 1 (scaled likewise): sets how far the surrogate's gradient sees.
    """
    import cv2

    layers = []
    for kind, k in model.occluder_order:
        z = float(model.fence.depth) if kind == "fence" else float(model.leaves.depth[k])
        layers.append(z)
    if not layers:
        z = jnp.zeros(1, jnp.float32)
        return OccupancyField(jnp.zeros((1, 2, 2), jnp.float32), jnp.zeros((1, 2), jnp.float32),
                              jnp.ones(1, jnp.float32), z + 1e-3)
    rasters, origins, texels = [], [], []
    for z in layers:
        sc = z if depth_scale else 1.0
        t = texel * sc
        x0, x1, y0, y1 = (e * sc for e in extent)
        x0, x1, y0, y1 = x0 - 0.3, x1 + 0.3, y0 - 0.3, y1 + 0.3
        xs = np.arange(x0, x1 + t, t, dtype=np.float64)
        ys = np.arange(y0, y1 + t, t, dtype=np.float64)
        X, Y = np.meshgrid(xs, ys)
        xy = jnp.asarray(np.stack([X.ravel(), Y.ravel()], 1), jnp.float32)
        occ = np.asarray(_occupancy_at(model, xy, z)).reshape(X.shape).astype(np.float32)
        sigma = blur * sc / t
        if sigma > 0:
            occ = cv2.GaussianBlur(occ, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
        rasters.append(occ)
        origins.append((xs[0], ys[0]))
        texels.append(t)
    h = max(r.shape[0] for r in rasters)
    w = max(r.shape[1] for r in rasters)
    stack = np.zeros((len(rasters), h, w), np.float32)
    for i, r in enumerate(rasters):
        stack[i, : r.shape[0], : r.shape[1]] = r
    return OccupancyField(jnp.asarray(stack), jnp.asarray(np.array(origins), jnp.float32),
                          jnp.asarray(texels, jnp.float32), jnp.asarray(layers, jnp.float32))


# ------------------------------------------------------------------------------------- statistical model


def expected_visible_fraction(density):
    """The model's expected visible fraction 1 - D (any number of views)."""
    return 1.0 - jnp.asarray(density)


def effective_views(samples, aperture, occluder_size, occluder_distance, focal_distance, aperture_y=None):
    """N_eff = min(N, 1 + A (1 - z_o / z_f) / s); with `aperture_y`, a 2-D aperture multiplies the two
    axes' factors (views independent along both), still capped at N."""
    ratio = 1.0 - jnp.asarray(occluder_distance) / jnp.asarray(focal_distance)
    per_axis = 1.0 + jnp.asarray(aperture) * ratio / jnp.asarray(occluder_size)
    if aperture_y is not None:
        per_axis = per_axis * (1.0 + jnp.asarray(aperture_y) * ratio / jnp.asarray(occluder_size))
    return jnp.minimum(jnp.asarray(samples, jnp.float32), per_axis)


def visibility_variance(density, samples, aperture, occluder_size, occluder_distance, focal_distance,
                        aperture_y=None):
    """The model's variance across target points of the visible fraction: D (1 - D) / N_eff."""
    d = jnp.asarray(density)
    n_eff = effective_views(samples, aperture, occluder_size, occluder_distance, focal_distance, aperture_y)
    return d * (1.0 - d) / n_eff


def visibility_variance_boolean(density, samples, aperture, occluder_size, occluder_distance, focal_distance):
    """Exact variance of the visible fraction for N views evenly spread over a line of length A, through a
    Boolean model of axis-aligned squares of side s (Poisson centres) shifting along a square side.

    Two views whose rays cross the occluder plane d apart are both unoccluded with probability
    (1 - D)^2 exp(lambda s (s - |d|)_+), lambda s^2 = -log(1 - D); the variance of the mean over N views is the
    mean of that covariance over all pairs.
    """
    d = float(density)
    n = int(samples)
    if n < 1:
        raise ValueError(f"samples must be at least 1, got {samples}")
    shift = float(aperture) * (1.0 - float(occluder_distance) / float(focal_distance))
    x = np.linspace(-0.5, 0.5, n) * shift if n > 1 else np.zeros(1)
    lam_s2 = -math.log(1.0 - d) if d < 1 else math.inf
    overlap = np.clip(1.0 - np.abs(x[:, None] - x[None, :]) / float(occluder_size), 0.0, None)
    cov = (1.0 - d) ** 2 * (np.exp(lam_s2 * overlap) - 1.0)
    return float(cov.mean())


def monte_carlo_visibility(seed: int, density: float, samples: int, aperture: float, occluder_size: float,
                           occluder_distance: float, focal_distance: float, *, points: int = 4000,
                           aperture_y: float = 0.0, texel_fraction: float = 1 / 12, window: float = 80.0) -> dict:
    """Simulate a Boolean model of squares (side s, density D) at z_o and N pinhole views evenly spread over a
    line (or, with `aperture_y`, an evenly spaced grid) of width A; measure the visible fraction per point.

    Returns {"mean", "variance", "seen_fraction", "per_point" (P,)} over `points` random target points at z_f.
    The occluder window is `window` squares wide, so the points sample many independent squares. Deterministic
    for `seed`.
    """
    rng = np.random.default_rng(seed)
    s, zo, zf = float(occluder_size), float(occluder_distance), float(focal_distance)
    if aperture_y > 0:
        k = max(1, int(round(math.sqrt(samples))))
        gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, k), np.linspace(-0.5, 0.5, max(1, samples // k)))
        cams = np.stack([gx.ravel() * aperture, gy.ravel() * aperture_y], 1)
    else:
        cams = np.stack([np.linspace(-0.5, 0.5, samples) * aperture if samples > 1 else np.zeros(1),
                         np.zeros(samples)], 1)
    side = window * s + abs(aperture) + abs(aperture_y)
    lam = -math.log(1.0 - density) / s**2 if density < 1 else 0.0
    count = rng.poisson(lam * (side + 2 * s) ** 2)
    centres = rng.uniform(-side / 2 - s, side / 2 + s, size=(count, 2))
    t = s * texel_fraction
    m = int(math.ceil(side / t)) + 1
    lo = -side / 2
    # Rasterise squares on a fine grid: cell index ranges per square (vectorised through a difference array).
    diff = np.zeros((m + 1, m + 1), np.int32)
    i0 = np.clip(np.ceil((centres[:, 0] - s / 2 - lo) / t), 0, m).astype(int)
    i1 = np.clip(np.floor((centres[:, 0] + s / 2 - lo) / t) + 1, 0, m).astype(int)
    j0 = np.clip(np.ceil((centres[:, 1] - s / 2 - lo) / t), 0, m).astype(int)
    j1 = np.clip(np.floor((centres[:, 1] + s / 2 - lo) / t) + 1, 0, m).astype(int)
    np.add.at(diff, (j0, i0), 1)
    np.add.at(diff, (j0, i1), -1)
    np.add.at(diff, (j1, i0), -1)
    np.add.at(diff, (j1, i1), 1)
    occ = np.cumsum(np.cumsum(diff, 0), 1)[:m, :m] > 0
    # Target points whose rays stay inside the simulated occluder window for every view.
    r = zo / zf
    half = (side / 2 - 2 * s - max(abs(aperture), abs(aperture_y))) / r
    tp = rng.uniform(-half, half, size=(points, 2))
    cross = tp[None, :, :] * r + cams[:, None, :] * (1.0 - r)  # (N, P, 2) on the occluder plane
    ii = np.clip(np.round((cross[..., 0] - lo) / t).astype(int), 0, m - 1)
    jj = np.clip(np.round((cross[..., 1] - lo) / t).astype(int), 0, m - 1)
    vis = ~occ[jj, ii]
    per_point = vis.mean(0)
    return {"mean": float(per_point.mean()), "variance": float(per_point.var()),
            "seen_fraction": float(vis.any(0).mean()), "per_point": per_point}


# ------------------------------------------------------------------------------------- from recordings


def recording_visibility(recording, surface, view=None, *, alpha=None) -> dict:
    """Visibility measured from a recording's occlusion masks, on a focal surface seen from a view.

    Each view's alpha is reprojected onto the surface by the integrator: the integral of alpha (with no
    masking) is, per output pixel, the fraction of the covering views that see it unoccluded, and times the
    weight it is the number of such views.

    Args:
        recording: a Recording; its masks are used unless `alpha` (N, H, W) is given.
        surface, view: as for `integrate`.

    Returns:
        {"visibility" (H, W), "seen_count" (H, W), "covered" (H, W) bool, "stats": VisibilityStats over the
        covered pixels, "seen_fraction", "mean_visibility", "std_visibility"}.
    """
    from .._errors import MaskError
    from .._integrate.api import integrate

    a = recording.masks if alpha is None else np.asarray(alpha, np.float32)
    if a is None:
        raise MaskError(f"{recording.source or 'recording'}: no occlusion masks to measure visibility from "
                        "(give alpha, or load masks / compute VDVI or depth masks)")
    rec = dataclasses.replace(recording, images=np.asarray(a, np.float32)[..., None], masks=None)
    out = integrate(rec, surface, view, alpha=False)
    vis = np.asarray(out.image[..., 0])
    weight = np.asarray(out.weight)
    covered = weight > 0.5
    count = vis * weight
    w = covered.reshape(-1).astype(np.float32)
    stats = visibility_stats(jnp.asarray(vis.reshape(1, -1)), jnp.asarray(w))
    seen = float((covered & (count >= 0.5)).sum() / max(covered.sum(), 1))
    return {"visibility": vis, "seen_count": count, "covered": covered, "stats": stats, "seen_fraction": seen,
            "mean_visibility": float(stats.mean), "std_visibility": float(stats.std)}


def mask_occupancy(recording, occluder_distance: float, view=None, *, alpha=None, blur: float = 0.0):
    """An occluder layer estimated from a recording's masks: (occupancy (H, W) in [0, 1], view Camera).

    Reprojected onto the plane at `occluder_distance` (view frame), an occluder in that plane is masked in
    every view, free space only in some: occupancy = 1 - (mean alpha over the views), sharpened by taking
    the fraction of views that agree it is masked. Pixels no view covers are 0.
    """
    from .._geometry.surfaces import Plane
    from .._integrate.api import integrate, resolve_view

    a = recording.masks if alpha is None else np.asarray(alpha, np.float32)
    rec = dataclasses.replace(recording, images=np.asarray(a, np.float32)[..., None], masks=None)
    cam = resolve_view(recording, view)
    out = integrate(rec, Plane.at_distance(float(occluder_distance)), cam, alpha=False)
    occ = np.where(np.asarray(out.weight) > 0.5, 1.0 - np.asarray(out.image[..., 0]), 0.0).astype(np.float32)
    if blur > 0:
        import cv2

        occ = cv2.GaussianBlur(occ, (0, 0), sigmaX=blur, sigmaY=blur)
    return occ, cam

