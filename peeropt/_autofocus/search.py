"""Autofocus: find the focal surface that makes the target sharpest.

Method (docs/conventions.md for the frames):

1. Evaluation view. The view is cropped to the ROI (if any) and both the view and the recorded images are
   downsampled by an integer factor `s` (INTER_AREA, intrinsics rescaled with the pixel-centre convention) so
   that the evaluation view has at most `max_pixels` pixels. Every score below is measured on that view.
2. Coarse sweep. Fronto-parallel planes (or world planes Z = z for "world-plane") uniform in inverse distance
   `u = 1 / d` along the view axis, one step = `step_px` pixels of disparity across the aperture at the
   evaluation resolution: `du = step_px / (f_s A)`, with `f_s` the evaluation focal length in pixels and `A`
   the aperture, the largest distance between two camera centres projected on the view's image plane (the
   view frame's x-y plane). The planes are integrated as focal stacks in batches of `batch` and scored with
   `peeropt._autofocus.measures.focus_measure`: coverage-corrected (noise floor from a per-view noise estimated once
   on the view's own raw image), normalised by the mean brightness, and evaluated only on pixels covered by
   at least `min_coverage` times the best-covered pixel of that integral, so a score does not rise just
   because fewer views overlap near the cameras.
   Planes and world planes are then scored by the detrended score `S(u) = s(u) - (s(u + delta) + s(u -
   delta)) / 2`, `delta = detrend_px` pixels of disparity (the sweep is extended by delta on both sides).
   Why: a target's own score is even in `u - u_target` (its blur grows with |u - u_target|), but foliage in
   front of it adds a score that rises smoothly towards the camera (less and less blurred leaf edges), which
   drags a plain peak nearer; on the 50-scene foliage set that bias was 0.7 px on average, the cause of every
   miss. The symmetric second difference cancels a linear trend and turns a quadratic one into a constant.
   Tilted and curved targets are not even in u under fronto-parallel planes, so their shapes use the plain
   score.
   With `relative=True` the detrended score is divided by the plain one, `R(u) = S(u) / s(u)`: the fraction
   by which a plane is sharper than its neighbours `delta` away, dimensionless. Why: on an airborne recording
   over a forest (F0) the canopy's sharpness is spread over metres of depth and dominates every absolute
   score, while the forest floor is a weak bump on the canopy's blur tail; relative to its neighbourhood the
   floor stands out most (5.5 % against at most 2.6 % for the canopy's peaks, figures/autofocus_f0.json). Planes with a
   plain score <= 0 (a noise-corrected measure at its floor) get R = -inf, so use a measure whose plain score
   stays positive ("teng").
3. Peaks. Local maxima of the (detrended) sweep curve, ranked by prominence; the best `peaks` are kept.
4. Refinement. All kept peaks are refined at once (a `jax.vmap` over the starts of one optimistix solve,
   `throw=False`, the outcome read from `sol.result`). Inverse distance is searched inside the peak's bracket
   `[u_(i-1), u_(i+1)]` (clipped to the sweep range); bounded parameters are reparameterised:
     - "plane", "world-plane": 1 parameter, `optx.GoldenSearch` over t in [0, 1], u = u_lo + t (u_hi - u_lo)
       (GoldenSearch of optimistix 0.1.0 mislocates brackets that do not start at 0, hence t).
     - "tilted-plane": (t, tilt_x, tilt_y), u = u_lo + sigmoid(t)(u_hi - u_lo), tilt = max_tilt tanh(.).
     - "cylinder": (t, log radius, axis angle); the axis lies in the view's x-y plane at `angle` from the
       view's y axis (0 = vertical), through the point at distance d + r on the ray of the ROI centre, so the
       front of the cylinder is at depth d there; angle = (pi / 2) tanh(.).
     - "half-sphere": (t, log sx, log sy, log sz) of `HalfSphere.create(z=d, ...)`, centred on the ROI centre
       ray.
   The multi-parameter kinds use `optx.NelderMead` with a simplex built here (the default initial simplex of
   optimistix 0.1.0 is wrong for 3 or more parameters).
   A cylinder is then refitted on the detrended score (`shape_detrend`): its radius is weakly determined by
   the plain score, which foliage in front biases; the refit starts from the best of a 5 x 5 grid of axis
   angles and radii about the plain fit (Nelder-Mead alone stays at the plain fit on the bumpy detrended
   score). On the 6 cylinder scenes of the accuracy experiment this took the worst radius error from -10.3 %
   (axis 4.5 degrees off) to within 8 %.
5. Choice. Occluders in front of the target (foliage, bars) make peaks nearer the camera than the target.
   `rule="farthest"` (default) takes the farthest refined peak whose score is at least `ratio` times the best
   refined score; `rule="best"` takes the best score; `rule="nearest"` the nearest peak within `ratio`.

6. Polish. The chosen surface is moved along the view axis (a golden-section search of the inverse-distance
   shift within `polish_px` full-resolution pixels, at least half an evaluation step) on the detrended score of
   a centred full-resolution crop of at most `polish_pixels` pixels of the ROI (or view), so that the
   downsampled evaluation does not limit the precision. Skipped when the evaluation view is already that.

`AutofocusResult.distance` is the depth along the view axis (view-frame z) where the ray through the image
centre meets the fitted surface (the ROI centre when that ray misses a curved surface).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._errors import SurfaceError
from .._geometry.cameras import Camera, Intrinsics
from .._geometry.surfaces import Cylinder, HalfSphere, Plane, Surface
from .._integrate.api import integrate_arrays, resolve_view
from .._io.recordings import Recording
from .measures import MEASURES, estimate_view_noise, focus_measure

__all__ = ["AutofocusResult", "Peak", "autofocus", "KINDS", "RULES", "sweep_geometry"]

KINDS = ("plane", "tilted-plane", "world-plane", "cylinder", "half-sphere")
RULES = ("farthest", "best", "nearest")
# Number of parameters each kind refines.
_N_PARAMS = {"plane": 1, "world-plane": 1, "tilted-plane": 3, "cylinder": 3, "half-sphere": 4}
# Integrals a vmapped solver step computes per start: GoldenSearch evaluates one point; NelderMead evaluates
# the reflection and one of expansion / contraction, and under vmap its shrink branch (n + 1 vertices) runs as
# a select on every step.
_EVALS_PER_STEP = {"plane": 1, "world-plane": 1, "tilted-plane": 6, "cylinder": 6, "half-sphere": 7}


@dataclasses.dataclass(frozen=True)
class Peak:
    """One peak of the sweep and its refinement.

    Attributes:
        index: index of the peak in the sweep.
        sweep_distance: the sweep plane's distance (m, along the view axis).
        sweep_score: its score in the sweep.
        prominence: its prominence in the sweep curve (score units).
        distance: the refined surface's distance along the view axis at the image centre (m).
        score: the refined surface's score.
        surface: the refined surface.
        converged: whether the solver reported success (`sol.result == optx.RESULTS.successful`).
        steps: solver steps taken.
    """

    index: int
    sweep_distance: float
    sweep_score: float
    prominence: float
    distance: float
    score: float
    surface: Surface
    converged: bool
    steps: int


@dataclasses.dataclass(frozen=True)
class AutofocusResult:
    """What `autofocus` found.

    Attributes:
        surface: the fitted surface (frame "view", or "world" for "world-plane").
        kind: the surface kind that was fitted.
        distance: depth of the fitted surface along the view axis at the image centre (m).
        score: its focus score (the measure on the evaluation view).
        sweep_distances: (K,) distances of the coarse sweep (m, near to far).
        sweep_scores: (K,) their scores.
        peaks: the refined peaks, nearest first.
        chosen_peak: index into `peaks` of the one returned.
        rule, ratio: the choice rule and its score ratio.
        reason: why that peak was chosen, in words.
        evaluations: integrals computed (sweep layers including batch padding, solver evaluations of every
            vmapped start, and the final scoring of the starts).
        timings: seconds spent in "prepare", "sweep", "refine" and "total".
        downsample: the evaluation resolution's downsampling factor s.
        aperture: the aperture A (m) and `focal_px` the evaluation focal length used for the sweep step.
        step_inverse_distance: the sweep step in 1 / m.
        view_noise: the per-view noise (fraction of the mean brightness) used by the coverage correction.
        sweep_plain_scores: (K,) the plain measure of the sweep planes; `sweep_scores` is the detrended score
            (the plain one when `detrend_px` = 0; divided by the plain one when `relative`), on which the peaks
            are found.
        detrend_px: the detrending offset (pixels of disparity across the aperture; 0 = plain score).
        measure: the focus measure used.
        polish: the full-resolution polish of the chosen peak (None when off): shift (full-resolution pixels),
            window, crop (x, y, w, h) in view pixels, steps, score, view noise and the distance before it.
            `distance`, `surface` and `score` are the polished ones; `peaks` keep the evaluation-resolution
            refinement.
        relative: whether the sweep, peak and polish scores are relative (`S(u) / s(u)`, see `autofocus`).
    """

    surface: Surface
    kind: str
    distance: float
    score: float
    sweep_distances: np.ndarray
    sweep_scores: np.ndarray
    peaks: tuple[Peak, ...]
    chosen_peak: int
    rule: str
    ratio: float
    reason: str
    evaluations: int
    timings: dict
    downsample: int
    aperture: float
    focal_px: float
    step_inverse_distance: float
    view_noise: float
    sweep_plain_scores: np.ndarray | None = None
    detrend_px: float = 0.0
    polish: dict | None = None
    measure: str = ""
    relative: bool = False

    @property
    def parameters(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self.surface.parameters().items()}


# ------------------------------------------------------------------------------------------- geometry


def sweep_geometry(recording: Recording, view: Camera) -> tuple[float, float]:
    """(aperture A in metres, view focal length in pixels) for the one-pixel disparity step `1 / (f A)`.

    A is the largest distance between two camera centres projected on the view's image plane (x-y of the view
    frame); f is the mean of the view's fx and fy.
    """
    R = np.asarray(view.T_world_camera.rotation, np.float64)
    c = np.asarray(view.T_world_camera.translation, np.float64)
    xy = ((recording.translation - c) @ R)[:, :2]
    hull = _hull_points(xy)
    diff = hull[:, None, :] - hull[None, :, :]
    aperture = float(np.sqrt(np.max(np.sum(diff**2, -1))))
    f = 0.5 * (float(view.intrinsics.fx) + float(view.intrinsics.fy))
    return aperture, f


def _hull_points(xy: np.ndarray) -> np.ndarray:
    """The extreme points of a 2-D point set (a superset of its convex hull's vertices), to keep the pairwise
    search small for long recordings."""
    if len(xy) <= 256:
        return xy
    angles = np.linspace(0.0, np.pi, 90, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles)], -1)
    proj = xy @ dirs.T
    idx = np.unique(np.concatenate([proj.argmin(0), proj.argmax(0)]))
    return xy[idx]


def _centre_ray(view: Camera, roi) -> np.ndarray:
    """View-frame direction (z = 1) of the ray through the ROI centre (the image centre without an ROI)."""
    intr = view.intrinsics
    if roi is None:
        u, v = (intr.width - 1) / 2.0, (intr.height - 1) / 2.0
    else:
        x, y, w, h = roi
        u, v = x + (w - 1) / 2.0, y + (h - 1) / 2.0
    return np.array([(u - float(intr.cx)) / float(intr.fx), (v - float(intr.cy)) / float(intr.fy), 1.0])


def surface_depth(surface: Surface, view: Camera, direction_view: np.ndarray) -> float:
    """View-frame depth where the view ray along `direction_view` (z = 1) meets `surface`; NaN on a miss."""
    d = jnp.asarray(direction_view, jnp.float32)
    if surface.frame == "view":
        t, hit = surface.intersect(jnp.zeros(3, jnp.float32), d)
    else:
        R, c = view.T_world_camera.rotation, view.T_world_camera.translation
        t, hit = surface.intersect(c, R @ d)
    return float(t) if bool(hit) else float("nan")


# ------------------------------------------------------------------------------------- parameterisations


def _sigmoid_u(t, lo, hi):
    return lo + jax.nn.sigmoid(t) * (hi - lo)


def _inverse_distance(kind: str, y, bracket):
    """The inverse distance u (1 / m, along the view axis at the ROI centre) that parameters `y` encode."""
    lo, hi = bracket[0], bracket[1]
    if kind in ("plane", "world-plane"):
        return lo + jnp.clip(y, 0.0, 1.0) * (hi - lo)
    return _sigmoid_u(y[0], lo, hi)


def _build_surface(kind: str, y, bracket, aux, du=0.0):
    """The surface of parameters `y` for a start with inverse-distance bracket (lo, hi), its inverse distance
    shifted by `du` (the same shape moved along the view axis; used by the detrended score).

    aux = (ray (3,) view-frame direction of the ROI centre, z = 1; world-plane gain g and camera z c_z;
    radius and scale starts; max tilt).
    """
    ray, g, cz, r0, max_tilt = aux["ray"], aux["g"], aux["cz"], aux["r0"], aux["max_tilt"]
    # A shift past infinity (u <= 0) would put the surface behind the camera: clamp it (the detrended score
    # then falls back to its near side, see `_detrend`).
    u = jnp.maximum(_inverse_distance(kind, y, bracket) + du, 1e-6)
    if kind in ("plane", "world-plane"):
        if kind == "plane":
            return Plane.at_distance(1.0 / u)
        return Plane.world_z(cz + g / u)
    d = 1.0 / u
    if kind == "tilted-plane":
        return Plane.at_distance(d, max_tilt * jnp.tanh(y[1]), max_tilt * jnp.tanh(y[2]))
    ray_unit = ray / jnp.linalg.norm(ray)
    front = ray * d  # the surface point on the ROI centre ray, at depth d
    if kind == "cylinder":
        r = r0 * jnp.exp(y[1])
        angle = 0.5 * math.pi * jnp.tanh(y[2])
        axis = jnp.stack([jnp.sin(angle), jnp.cos(angle), jnp.zeros_like(angle)])
        return Cylinder(front + r * ray_unit, axis, r)
    if kind == "half-sphere":
        sx, sy, sz = (r0 * jnp.exp(y[k]) for k in (1, 2, 3))
        return HalfSphere.create(front[2], sx=sx, sy=sy, sz=sz, tx=front[0], ty=front[1])
    raise SurfaceError(f"unknown surface kind {kind!r}")


def _initial(kind: str, n_starts: int):
    """Start points (K, n) or (K,) and the initial simplex step of each parameter (n,)."""
    if kind in ("plane", "world-plane"):
        return jnp.full((n_starts,), 0.5), None
    n = _N_PARAMS[kind]
    # Steps: the whole bracket in t (sigmoid(+-1) = 0.27 / 0.73), ~15 degrees of tilt or axis, a factor 2 in
    # radius / scale.
    steps = {"tilted-plane": [1.0, 0.3, 0.3], "cylinder": [1.0, math.log(2.0), 0.35],
             "half-sphere": [1.0, math.log(2.0), math.log(2.0), math.log(2.0)]}[kind]
    return jnp.zeros((n_starts, n)), jnp.asarray(steps, jnp.float32)


# ------------------------------------------------------------------------------------------ evaluation


def _score(images, cameras, view, alpha, surface, view_noise, min_coverage, *, measure, extent=False):
    out = integrate_arrays(images, cameras, view, surface, alpha)

    def one(image, weight):
        # Relative coverage: only pixels that at least this fraction of the best-covered pixel's views see.
        threshold = jnp.maximum(1.0, min_coverage * jnp.max(weight))
        score = focus_measure(image, weight, measure=measure, min_weight=threshold, view_noise=view_noise)
        if extent:
            # A curved surface can shrink until only a sharp patch is hit (the measure is a mean over the hit
            # pixels): weighting by the fraction of pixels it covers makes the score a sum over the view.
            score = score * jnp.sqrt(jnp.mean((weight >= threshold).astype(score.dtype)))
        return score

    if out.weight.ndim == 3:
        return jax.vmap(one)(out.image, out.weight)
    return one(out.image, out.weight)


def _detrend(s0, s_near, s_far, far_ok, relative=False):
    """The detrended score `s(u) - (s(u + delta) + s(u - delta)) / 2` (near side alone past infinity), divided
    by `s(u)` when `relative` (-inf where `s(u) <= 0`).

    A target's own score is an even function of `u - u_target` (the blur grows with |u - u_target|), while
    occluder layers nearer the camera and the falling overlap of the views add a smooth trend; the symmetric
    second difference cancels the trend's linear part and turns its quadratic part into a constant, so neither
    shifts the peak.
    """
    d = jnp.where(far_ok, s0 - 0.5 * (s_near + s_far), s0 - s_near)
    if not relative:
        return d
    positive = s0 > 0
    # Double where: no division by a non-positive score even in the discarded branch.
    return jnp.where(positive, d / jnp.where(positive, s0, 1.0), -jnp.inf)


def _detrended_score(score_fn, kind, y, bracket, aux, delta, relative=False):
    """Detrended score of the surface of parameters `y`, from one focal stack of three shifted copies."""
    shifts = jnp.stack([jnp.zeros_like(delta), delta, -delta])
    surfaces = jax.vmap(lambda du: _build_surface(kind, y, bracket, aux, du))(shifts)
    s = score_fn(surfaces)
    return _detrend(s[0], s[1], s[2], _inverse_distance(kind, y, bracket) - delta > 0, relative)


@functools.partial(jax.jit, static_argnames=("kind", "measure"))
def _sweep_scores(images, cameras, view, alpha, inv_distances, aux, view_noise, min_coverage, *, kind, measure):
    """Scores (B,) of the sweep planes at inverse distances (B,)."""
    if kind == "world-plane":
        surfaces = jax.vmap(Plane.world_z)(aux["cz"] + aux["g"] / inv_distances)
    else:
        surfaces = jax.vmap(Plane.at_distance)(1.0 / inv_distances)
    return _score(images, cameras, view, alpha, surfaces, view_noise, min_coverage, measure=measure)


@functools.partial(jax.jit, static_argnames=("kind", "measure", "max_steps", "rtol", "atol", "detrend", "relative"))
def _refine(images, cameras, view, alpha, y0, offsets, brackets, aux, view_noise, min_coverage, scale, delta, *,
            kind, measure, max_steps, rtol, atol, detrend, relative=False):
    """Vmapped multi-start refinement: (y (K, ...), score (K,), result codes (K,), steps (K,))."""

    def score_fn(surface):
        return _score(images, cameras, view, alpha, surface, view_noise, min_coverage, measure=measure,
                      extent=kind in ("cylinder", "half-sphere"))

    def objective(y, bracket):
        if detrend:
            s = _detrended_score(score_fn, kind, y, bracket, aux, delta, relative)
        else:
            # The shape parameters are fitted on the plain score (three integrals per evaluation would triple
            # the cost); the polish then moves the fitted shape along the view axis on the detrended score.
            s = score_fn(_build_surface(kind, y, bracket, aux))
        return -s / scale

    def solve(y_start, bracket):
        fn = lambda y, args: objective(y, args)  # noqa: E731
        if kind in ("plane", "world-plane"):
            solver = optx.GoldenSearch(rtol=rtol, atol=atol)
            options = {"lower": jnp.asarray(0.0), "upper": jnp.asarray(1.0)}
            sol = optx.minimise(fn, solver, y_start, bracket, options=options, max_steps=max_steps, throw=False)
        else:
            # The parameters as a tuple of scalars, scaled so that one unit is the wanted initial step: with
            # scalar leaves optimistix 0.1.0 builds a correct initial simplex (vertex i + 1 = start + adelta
            # along axis i); for one vector leaf of 3 or more entries its simplex is degenerate, and
            # `y0_simplex` cannot be used with `minimise` (the function is traced on the simplex's shape).
            solver = optx.NelderMead(rtol=rtol, atol=atol, adelta=1.0, rdelta=0.0)
            z0 = tuple(y_start[i] / offsets[i] for i in range(y_start.shape[0]))
            fz = lambda z, args: objective(jnp.stack(z) * offsets, args)  # noqa: E731
            sol = optx.minimise(fz, solver, z0, bracket, max_steps=max_steps, throw=False)
            sol = eqx.tree_at(lambda x: x.value, sol, jnp.stack(sol.value) * offsets)
        y = sol.value
        return y, -objective(y, bracket) * scale, sol.result._value, sol.stats["num_steps"]

    return jax.vmap(solve)(y0, brackets)


_TILT_GRID_DEG = (-30.0, -15.0, 0.0, 15.0, 30.0)
_TILT_GRID_SIZE = len(_TILT_GRID_DEG) ** 2


@functools.partial(jax.jit, static_argnames=("measure",))
def _tilt_grid_start(images, cameras, view, alpha, y0, brackets, aux, view_noise, min_coverage, *, measure):
    """Starts (K, 3) of the tilted-plane refinement: each start's t with the best tilts of a coarse grid
    (`_TILT_GRID_DEG` about x and y, clipped inside the tilt bound) on the plain score."""
    g = jnp.asarray(_TILT_GRID_DEG, jnp.float32) * (math.pi / 180.0)
    g = jnp.clip(g / aux["max_tilt"], -0.95, 0.95)
    gx, gy = jnp.meshgrid(g, g, indexing="ij")
    tilts = jnp.arctanh(jnp.stack([gx.ravel(), gy.ravel()], -1))  # (G, 2) parameters of the tilts

    def one(y_start, bracket):
        ys = jnp.concatenate([jnp.broadcast_to(y_start[:1], (tilts.shape[0], 1)), tilts], -1)
        surfaces = jax.vmap(lambda y: _build_surface("tilted-plane", y, bracket, aux))(ys)
        s = _score(images, cameras, view, alpha, surfaces, view_noise, min_coverage, measure=measure)
        s = jnp.where(jnp.isfinite(s), s, -jnp.inf)
        return ys[jnp.argmax(s)]

    return jax.lax.map(lambda a: one(*a), (y0, brackets))


_CYL_GRID_ANGLE_DEG = (-8.0, -4.0, 0.0, 4.0, 8.0)
_CYL_GRID_RADIUS = (0.8, 0.9, 1.0, 1.1, 1.25)
_CYL_GRID_SIZE = len(_CYL_GRID_ANGLE_DEG) * len(_CYL_GRID_RADIUS)


@functools.partial(jax.jit, static_argnames=("measure",))
def _cylinder_grid_start(images, cameras, view, alpha, ys, brackets, aux, view_noise, min_coverage, delta, *,
                         measure):
    """Starts (K, 3) of the detrended cylinder refit: each plain fit with the best of a grid of axis angles
    (`_CYL_GRID_ANGLE_DEG` about the fitted one) and radius factors (`_CYL_GRID_RADIUS`), its front kept, on
    the detrended score."""
    da = jnp.asarray(_CYL_GRID_ANGLE_DEG, jnp.float32) * (math.pi / 180.0)
    dr = jnp.log(jnp.asarray(_CYL_GRID_RADIUS, jnp.float32))
    ga, gr = jnp.meshgrid(da, dr, indexing="ij")
    ga, gr = ga.ravel(), gr.ravel()

    def score_fn(surface):
        return _score(images, cameras, view, alpha, surface, view_noise, min_coverage, measure=measure, extent=True)

    def one(y, bracket):
        angle = 0.5 * math.pi * jnp.tanh(y[2]) + ga
        y_angle = jnp.arctanh(jnp.clip(angle / (0.5 * math.pi), -0.999, 0.999))
        cand = jnp.stack([jnp.broadcast_to(y[0], ga.shape), y[1] + gr, y_angle], -1)
        s = jax.vmap(lambda c: _detrended_score(score_fn, "cylinder", c, bracket, aux, delta))(cand)
        s = jnp.where(jnp.isfinite(s), s, -jnp.inf)
        return cand[jnp.argmax(s)]

    return jax.lax.map(lambda a: one(*a), (ys, brackets))


@functools.partial(jax.jit, static_argnames=("kind", "measure", "max_steps", "detrend", "relative"))
def _polish(images, cameras, view, alpha, y, bracket, aux, view_noise, min_coverage, delta, half_width, *,
            kind, measure, max_steps, detrend, relative=False):
    """Move a fitted surface along the view axis: golden-section search of the shift du in [-w, w] (inverse
    distance) on the (detrended) score at the polish resolution. Returns (du, score, result code, steps)."""

    def score_fn(surface):
        return _score(images, cameras, view, alpha, surface, view_noise, min_coverage, measure=measure,
                      extent=kind in ("cylinder", "half-sphere"))

    def objective(t, args):
        # Shifting the bracket moves the encoded inverse distance by du for every kind (u = lo + a (hi - lo)),
        # and the far-side test of the detrended score sees the shifted value.
        br = bracket + (2.0 * jnp.clip(t, 0.0, 1.0) - 1.0) * half_width
        if detrend:
            s = _detrended_score(score_fn, kind, y, br, aux, delta, relative)
        else:
            s = score_fn(_build_surface(kind, y, br, aux))
        return -s

    # The window is narrowed a fixed number of times (`max_steps`, chosen by the caller for the wanted
    # precision); zero tolerances keep a flat score from stopping it early.
    solver = optx.GoldenSearch(rtol=0.0, atol=0.0)
    options = {"lower": jnp.asarray(0.0), "upper": jnp.asarray(1.0)}
    sol = optx.minimise(objective, solver, jnp.asarray(0.5), None, options=options, max_steps=max_steps,
                        throw=False)
    t = sol.value
    return ((2.0 * jnp.clip(t, 0.0, 1.0) - 1.0) * half_width, -objective(t, None), sol.result._value,
            sol.stats["num_steps"])


# -------------------------------------------------------------------------------------------- helpers


def _check_roi(roi, width: int, height: int):
    if roi is None:
        return None
    try:
        vals = [float(v) for v in roi]
    except (TypeError, ValueError):
        raise ValueError(f"roi must be four integers (x, y, w, h) in pixels, got {roi!r}") from None
    if len(vals) != 4 or any(v != int(v) for v in vals):
        raise ValueError(f"roi must be four integers (x, y, w, h) in pixels, got {roi!r}")
    x, y, w, h = (int(v) for v in vals)
    if w < 8 or h < 8:
        raise ValueError(f"roi {roi!r} is too small: width and height must be at least 8 pixels")
    if x < 0 or y < 0 or x + w > width or y + h > height:
        raise ValueError(f"roi (x={x}, y={y}, w={w}, h={h}) lies outside the view of {width} x {height} pixels "
                         f"(W x H): need 0 <= x, x + w <= {width}, 0 <= y, y + h <= {height}")
    return x, y, w, h


def _evaluation_setup(recording: Recording, view: Camera, roi, max_pixels: int, downsample):
    """Downsampled images, cameras, alpha and the cropped, downsampled view."""
    intr = view.intrinsics
    if roi is not None:
        x, y, w, h = roi
        intr = Intrinsics(intr.fx, intr.fy, intr.cx - x, intr.cy - y, w, h)
    if downsample is None:
        downsample = max(1, math.ceil(math.sqrt(intr.width * intr.height / max_pixels)))
    s = int(downsample)
    if s < 1:
        raise ValueError(f"downsample must be a positive integer, got {downsample}")
    vw, vh = max(8, intr.width // s), max(8, intr.height // s)
    view_s = Camera(intr.resized(vw, vh) if s > 1 else intr, view.T_world_camera)
    iw, ih = max(8, recording.width // s), max(8, recording.height // s)
    if s > 1:
        imgs = np.stack([cv2.resize(np.asarray(im, np.float32), (iw, ih), interpolation=cv2.INTER_AREA)
                         for im in recording.images])
        imgs = imgs.reshape(len(recording), ih, iw, -1)
        alpha = None if recording.masks is None else np.stack(
            [cv2.resize(m, (iw, ih), interpolation=cv2.INTER_AREA) for m in recording.masks])
        cams = recording.cameras()
        cams = Camera(cams.intrinsics.resized(iw, ih), cams.T_world_camera)
    else:
        imgs = np.asarray(recording.images, np.float32)
        alpha = recording.masks
        cams = recording.cameras()
    alpha = None if alpha is None else jnp.asarray(alpha, jnp.float32)
    return jnp.asarray(imgs), cams, alpha, view_s, s


def _polish_setup(recording: Recording, view: Camera, roi, max_pixels: int):
    """Full-resolution images (their own dtype: uint8 stays uint8), cameras, alpha and a view cropped to the
    centre of the ROI (or the view) with at most `max_pixels` pixels; also the crop (x, y, w, h)."""
    intr = view.intrinsics
    x, y, w, h = (0, 0, intr.width, intr.height) if roi is None else roi
    wc = min(w, max(8, int(math.sqrt(max_pixels * w / h))))
    hc = min(h, max(8, max_pixels // wc))
    x0, y0 = x + (w - wc) // 2, y + (h - hc) // 2
    view_c = Camera(Intrinsics(intr.fx, intr.fy, intr.cx - x0, intr.cy - y0, wc, hc), view.T_world_camera)
    imgs = np.asarray(recording.images)
    if not (imgs.dtype == np.uint8 or imgs.dtype == np.float32):
        imgs = imgs.astype(np.float32)
    alpha = None if recording.masks is None else jnp.asarray(recording.masks, jnp.float32)
    return jnp.asarray(imgs), recording.cameras(), alpha, view_c, (x0, y0, wc, hc)


def _same_intrinsics(a: Camera, b: Camera) -> bool:
    ia, ib = a.intrinsics, b.intrinsics
    return (ia.width, ia.height) == (ib.width, ib.height) and all(
        abs(float(getattr(ia, k)) - float(getattr(ib, k))) < 1e-6 for k in ("fx", "fy", "cx", "cy"))


def _raw_view_noise(recording: Recording, view_index: int | None, view_s: Camera, images, cameras, alpha):
    """Per-view noise of the coverage model, from one raw image at the evaluation resolution (weight 1)."""
    idx = len(recording) // 2 if view_index is None else view_index
    img = images[idx]
    w = jnp.ones(img.shape[:2], jnp.float32) if alpha is None else alpha[idx]
    return float(_view_noise_jit(img, w))


_view_noise_jit = jax.jit(estimate_view_noise)


def find_peaks(scores: np.ndarray) -> list[tuple[int, float]]:
    """Local maxima (index, prominence) of a 1-D curve, most prominent first.

    A plateau counts once (its first index); the ends count when they are higher than their neighbour.
    Prominence: the height above the higher of the two lowest points separating the peak from higher
    ground on either side (the curve's minimum where no higher point exists on that side).
    """
    s = np.asarray(scores, np.float64)
    n = len(s)
    if n == 1:
        return [(0, float(s[0]))]
    out = []
    for i in range(n):
        left = s[i - 1] if i > 0 else -np.inf
        right = s[i + 1] if i < n - 1 else -np.inf
        if s[i] > left and s[i] >= right:
            j = i - 1
            lmin = s[i]
            while j >= 0 and s[j] <= s[i]:
                lmin = min(lmin, s[j])
                j -= 1
            if j < 0:
                lmin = min(lmin, s[: i + 1].min())
            k = i + 1
            rmin = s[i]
            while k < n and s[k] <= s[i]:
                rmin = min(rmin, s[k])
                k += 1
            if k >= n:
                rmin = min(rmin, s[i:].min())
            base = max(lmin if i > 0 else -np.inf, rmin if i < n - 1 else -np.inf)
            if not np.isfinite(base):
                base = s.min()
            out.append((i, float(s[i] - base)))
    out.sort(key=lambda p: -p[1])
    return out


def choose_peak(distances, scores, rule: str, ratio: float) -> tuple[int, str]:
    """Index of the chosen peak and the reason, for refined peaks at `distances` with `scores`."""
    distances = np.asarray(distances, np.float64)
    scores = np.asarray(scores, np.float64)
    best = int(np.argmax(scores))
    if rule == "best" or len(scores) == 1:
        return best, f"the highest score ({scores[best]:.4g}) of {len(scores)} peak(s)"
    ok = np.flatnonzero(scores >= ratio * scores[best]) if scores[best] > 0 else np.array([best])
    pick = int(ok[np.argmax(distances[ok])]) if rule == "farthest" else int(ok[np.argmin(distances[ok])])
    word = "farthest" if rule == "farthest" else "nearest"
    if pick == best:
        return pick, (f"the {word} of the {len(ok)} peak(s) scoring at least {ratio:g} x the best, and itself "
                      f"the best ({scores[best]:.4g})")
    return pick, (f"the {word} of the {len(ok)} peak(s) scoring at least {ratio:g} x the best ({scores[best]:.4g} "
                  f"at {distances[best]:.3f} m): score {scores[pick]:.4g} at {distances[pick]:.3f} m; nearer peaks "
                  "are taken for occluder layers in front of the target" if rule == "farthest" else
                  f"the {word} of the {len(ok)} peak(s) scoring at least {ratio:g} x the best")


# ---------------------------------------------------------------------------------------------- public


def autofocus(
    recording: Recording,
    view: Camera | int | None = None,
    *,
    surface: str = "plane",
    roi=None,
    measure: str | None = None,
    near: float | None = None,
    far: float | None = None,
    peaks: int = 3,
    rule: str = "farthest",
    ratio: float = 0.3,
    step_px: float = 1.0,
    max_sweep: int = 96,
    max_pixels: int = 96 * 96,
    downsample: int | None = None,
    min_coverage: float = 0.5,
    view_noise: float | None = None,
    batch: int = 8,
    max_tilt_deg: float = 60.0,
    radius: float | None = None,
    max_steps: int | None = None,
    tol: float = 1e-3,
    detrend_px: float = 2.0,
    relative: bool = False,
    shape_detrend: bool = True,
    polish: bool = True,
    polish_pixels: int = 128 * 128,
    polish_px: float = 2.0,
    progress: bool = False,
) -> AutofocusResult:
    """Find the focal surface that makes the view sharpest (see the module docstring for the method).

    Args:
        recording: the posed images (at least 2, with distinct camera centres).
        view: the virtual camera: None (the middle image's camera), an image index or a Camera.
        surface: "plane" (fronto-parallel), "tilted-plane", "world-plane" (Z = z, e.g. airborne ground),
            "cylinder" or "half-sphere".
        roi: optional (x, y, w, h) in view pixels (x = column) scored instead of the whole view.
        measure: a focus measure of `peeropt._autofocus.measures.MEASURES` (or "tenengrad"); default "tenv" for the
            one-parameter kinds (on foliage scenes its peak is the least pulled towards the occluders) and
            "tenengrad" for the shape fits (its mean gradient energy rewards a surface that is sharp over the
            whole target; the variance of TENV rewards a surface that makes a few edges very sharp).
        near, far: sweep range along the view axis (m), 0 < near < far. Defaults: the distances at which the
            disparity across the aperture is half the evaluation view's width (near; the extreme views then
            overlap on half the view) and `step_px`
            pixels (far).
        peaks: number of peaks refined (K starts of the vmapped solve).
        rule, ratio: how a peak is chosen (`RULES`): "farthest" peak scoring at least `ratio` x the best
            (default), the "best" one, or the "nearest" within `ratio`.
        step_px: sweep step in pixels of disparity across the aperture at the evaluation resolution.
        max_sweep: at most this many sweep planes; a longer sweep gets a coarser step (recorded in the result).
        max_pixels: the evaluation view (ROI or view) is downsampled to at most this many pixels.
        downsample: explicit integer downsampling factor instead of `max_pixels`.
        min_coverage: score only pixels seen by at least this fraction of the best-covered pixel's views.
        view_noise: per-view noise of the coverage correction; None estimates it on the view's raw image.
        batch: sweep planes integrated per focal stack.
        max_tilt_deg: bound of the tilts ("tilted-plane").
        radius: start radius (cylinder) or scale (half-sphere) in metres; default the half-width of the
            view's footprint at the peak distance.
        max_steps: solver steps per start (default 40 for 1 parameter, 150 for more).
        tol: solver tolerance (t in [0, 1] and the relative score).
        detrend_px: offset delta of the detrended score `s(u) - (s(u + delta) + s(u - delta)) / 2`, in pixels
            of disparity across the aperture at the resolution being scored; 0 scores the plain measure.
            Used by "plane" and "world-plane" only.
        relative: score planes by the detrended score divided by the plain one, `S(u) / s(u)` (the fraction by
            which a plane is sharper than its neighbours; module docstring, step 2): peaks are found, ranked,
            refined, chosen and polished on it. "plane" and "world-plane" with `detrend_px` > 0 only; use a
            measure whose plain score stays positive (e.g. "teng").
        shape_detrend: "cylinder": after the Nelder-Mead fit on the plain score, refit all parameters on the
            detrended score (offset `detrend_px`), starting from the best of a 5 x 5 grid of axis angles (+-8
            degrees) and radii (x 0.8 .. 1.25) about that fit, with half the initial simplex; the
            polish then uses the detrended score too. No effect on the other kinds or with `detrend_px` = 0.
        polish: move the chosen surface along the view axis at full resolution (golden-section search of the
            detrended score within `polish_px` full-resolution pixels, at least half an evaluation pixel, of the
            refined distance) on a centred crop of the ROI (or view) of at most `polish_pixels` pixels.
        progress: show a progress bar on the sweep.

    Returns:
        AutofocusResult.

    Raises:
        ValueError: an unknown kind, measure or rule, an ROI outside the view, too few views or no baseline.
        SurfaceError: a sweep range behind the camera (near <= 0 or far <= near), a view parallel to the world
            plane ("world-plane").
    """
    t_start = time.perf_counter()
    if surface not in KINDS:
        raise ValueError(f"unknown surface kind {surface!r}; known: {', '.join(KINDS)}")
    if measure is None:
        measure = "tenv" if surface in ("plane", "world-plane") else "tenengrad"
    if measure not in MEASURES and measure != "tenengrad":
        raise ValueError(f"unknown focus measure {measure!r}; known: {', '.join(sorted(MEASURES))}, tenengrad")
    if rule not in RULES:
        raise ValueError(f"unknown peak rule {rule!r}; known: {', '.join(RULES)}")
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"ratio must lie in [0, 1], got {ratio}")
    if int(peaks) < 1:
        raise ValueError(f"peaks must be at least 1, got {peaks}")
    if not (detrend_px >= 0 and math.isfinite(detrend_px)):
        raise ValueError(f"detrend_px must be a finite number >= 0, got {detrend_px}")
    if not isinstance(relative, (bool, np.bool_)):
        raise ValueError(f"relative must be True or False, got {relative!r}")
    relative = bool(relative)
    if not isinstance(shape_detrend, (bool, np.bool_)):
        raise ValueError(f"shape_detrend must be True or False, got {shape_detrend!r}")
    if relative and (surface not in ("plane", "world-plane") or detrend_px == 0):
        raise ValueError(f"relative=True needs surface 'plane' or 'world-plane' and detrend_px > 0, got surface "
                         f"{surface!r}, detrend_px {detrend_px}")
    if len(recording) < 2:
        raise ValueError(f"autofocus needs at least 2 views with distinct centres, the recording has "
                         f"{len(recording)}")
    view_index = view if isinstance(view, (int, np.integer)) else None
    cam_view = resolve_view(recording, view)
    if view_index is not None:
        view_index = recording._index(view_index)
    roi = _check_roi(roi, cam_view.intrinsics.width, cam_view.intrinsics.height)
    aperture, f_full = sweep_geometry(recording, cam_view)
    if aperture <= 1e-9:
        raise ValueError("autofocus needs a baseline: all camera centres project to one point in the view")

    images, cameras, alpha, view_s, s = _evaluation_setup(recording, cam_view, roi, max_pixels, downsample)
    f_s = f_full / s
    du_px = 1.0 / (f_s * aperture)  # inverse distance of one pixel of disparity across the aperture
    if near is None:
        near = f_s * aperture / max(4.0 * step_px, view_s.intrinsics.width / 2.0)
    if far is None:
        far = f_s * aperture / step_px
    near, far = float(near), float(far)
    if not (near > 0 and math.isfinite(near)):
        raise SurfaceError(f"the sweep range starts behind the camera: near = {near} m must be positive")
    if not (far > near and math.isfinite(far)):
        raise SurfaceError(f"the sweep range is empty: far = {far} m must be finite and larger than near = {near} m")
    u_near, u_far = 1.0 / near, 1.0 / far
    n_steps = int(math.floor((u_near - u_far) / (step_px * du_px))) + 1
    n_steps = min(max(n_steps, 3), int(max_sweep))
    u = np.linspace(u_near, u_far, n_steps)  # near to far
    step_u = float(abs(u[1] - u[0]))

    ray = _centre_ray(cam_view, roi)
    R_view = np.asarray(cam_view.T_world_camera.rotation, np.float64)
    g = float((R_view @ ray)[2])
    cz = float(cam_view.T_world_camera.translation[2])
    if surface == "world-plane" and abs(g) < 1e-3:
        raise SurfaceError("the view axis is parallel to the world plane Z = const: no world plane is in front")
    user_noise = view_noise is not None
    if view_noise is None:
        view_noise = _raw_view_noise(recording, view_index, view_s, images, cameras, alpha)
    vn = jnp.asarray(view_noise, jnp.float32)
    mc = jnp.asarray(min_coverage, jnp.float32)
    aux0 = {"ray": jnp.asarray(ray, jnp.float32), "g": jnp.asarray(g, jnp.float32),
            "cz": jnp.asarray(cz, jnp.float32)}
    sweep_kind = "world-plane" if surface == "world-plane" else "plane"
    t_prepared = time.perf_counter()

    # --- coarse sweep in batches of fixed shape (one compilation), extended by the detrending offset on both
    # sides (on the far side only while the plane stays in front of the camera)
    # Detrending needs a score that is even in u about the target: true for fronto-parallel planes, not for a
    # tilted or curved target swept by fronto-parallel planes, whose shapes are fitted on the plain score.
    delta = float(detrend_px) * du_px if surface in ("plane", "world-plane") else 0.0
    n_ext = int(math.ceil(delta / step_u - 1e-6)) if delta > 0 else 0
    u_near_ext = u_near + step_u * np.arange(n_ext, 0, -1)
    u_far_ext = u_far - step_u * np.arange(1, n_ext + 1)
    u_far_ext = u_far_ext[u_far_ext > 0.01 * step_u]
    u_all = np.concatenate([u_near_ext, u, u_far_ext])  # near to far
    n_all = len(u_all)
    n_batches = math.ceil(n_all / batch)
    padded = np.concatenate([u_all, np.full(n_batches * batch - n_all, u_all[-1])]).astype(np.float32)
    chunks = range(n_batches)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc=f"sweep {n_steps} planes", unit="batch")
    scores = []
    for b in chunks:
        sc = _sweep_scores(images, cameras, view_s, alpha, jnp.asarray(padded[b * batch:(b + 1) * batch]),
                           aux0, vn, mc, kind=sweep_kind, measure=measure)
        scores.append(np.asarray(sc))
    all_scores = np.concatenate(scores)[:n_all].astype(np.float64)
    all_scores = np.where(np.isfinite(all_scores), all_scores, np.nan)
    sweep_plain = all_scores[len(u_near_ext):len(u_near_ext) + n_steps]
    if delta > 0:
        # The scores at u +- delta, linear in u between sweep planes (exact when delta is a whole number of
        # steps); past the far end of the extended sweep only the near side exists.
        asc_u, asc_s = u_all[::-1], all_scores[::-1]
        s_near = np.interp(u + delta, asc_u, asc_s)
        s_far = np.interp(u - delta, asc_u, asc_s)
        sweep_scores = np.where(u - delta >= asc_u[0] - 1e-12 * abs(asc_u[0]), sweep_plain - 0.5 * (s_near + s_far),
                                sweep_plain - s_near)
        if relative:
            with np.errstate(divide="ignore", invalid="ignore"):
                sweep_scores = np.where(sweep_plain > 0, sweep_scores / sweep_plain, -np.inf)
    else:
        sweep_scores = sweep_plain
    sweep_scores = np.where(np.isfinite(sweep_scores), sweep_scores, -np.inf)
    evaluations = n_batches * batch
    t_swept = time.perf_counter()

    # --- peaks and their refinement
    found = find_peaks(np.where(np.isfinite(sweep_scores), sweep_scores, np.nanmin(sweep_scores[np.isfinite(
        sweep_scores)]) if np.isfinite(sweep_scores).any() else 0.0))[: int(peaks)]
    k = int(peaks)
    starts = [found[i % len(found)] for i in range(k)]  # fixed K: repeat peaks to keep one compilation
    idx = np.array([p[0] for p in starts])
    lo = u[np.clip(idx + 1, 0, n_steps - 1)]  # farther neighbour: smaller inverse distance
    hi = u[np.clip(idx - 1, 0, n_steps - 1)]
    brackets = jnp.asarray(np.stack([lo, hi], -1), jnp.float32)
    d_peak = 1.0 / u[idx]
    half_width = d_peak * 0.5 * view_s.intrinsics.width / f_s
    r0 = float(np.median(half_width)) if radius is None else float(radius)
    aux = dict(aux0, r0=jnp.asarray(r0, jnp.float32),
               max_tilt=jnp.asarray(math.radians(max_tilt_deg), jnp.float32))
    y0, offsets = _initial(surface, k)
    if surface in ("plane", "world-plane"):
        # t = (u_peak - lo) / (hi - lo): the sweep peak's position inside its bracket.
        y0 = jnp.asarray(np.where(hi > lo, (u[idx] - lo) / np.maximum(hi - lo, 1e-30), 0.5), jnp.float32)
    else:
        t0 = (u[idx] - lo) / np.maximum(hi - lo, 1e-30)
        t0 = np.clip(np.where(hi > lo, t0, 0.5), 0.05, 0.95)
        y0 = y0.at[:, 0].set(jnp.asarray(np.log(t0 / (1 - t0)), jnp.float32))
    if surface == "tilted-plane":
        # Coarse tilt grid at each start's sweep distance: the Nelder-Mead run from zero tilt can leave a tilt
        # at its start (one 25-degree scene stayed 13.7 degrees off), so it also starts from the best grid tilts;
        # it is also run from zero tilt (the better run of each peak is kept).
        y_grid = _tilt_grid_start(images, cameras, view_s, alpha, y0, brackets, aux, vn, mc, measure=measure)
        y0 = jnp.concatenate([y0, y_grid])
        brackets = jnp.concatenate([brackets, brackets])
        evaluations += k * _TILT_GRID_SIZE
    if max_steps is None:
        max_steps = 40 if _N_PARAMS[surface] == 1 else 150
    best_sweep = float(np.max(sweep_scores)) if np.isfinite(sweep_scores).any() else 1.0
    scale = jnp.asarray(max(abs(best_sweep), 1e-12), jnp.float32)
    detrend = delta > 0
    ys, ref_scores, results, steps = _refine(
        images, cameras, view_s, alpha, y0, offsets if offsets is not None else jnp.ones((1,)), brackets, aux,
        vn, mc, scale, jnp.asarray(delta, jnp.float32), kind=surface, measure=measure, max_steps=int(max_steps),
        rtol=float(tol), atol=float(tol), detrend=detrend, relative=relative)
    ys, ref_scores, results, steps = (np.array(a) for a in (ys, ref_scores, results, steps))
    if surface == "tilted-plane":
        # Two runs per peak (zero tilt, best grid tilt): keep the better.
        second = np.where(np.nan_to_num(ref_scores[k:], nan=-np.inf) > np.nan_to_num(ref_scores[:k], nan=-np.inf))[0]
        for a in (ys, ref_scores, results, steps):
            a[second] = a[k + second]
        steps = np.maximum(steps[:k], steps[k:])
        ys, ref_scores, results = ys[:k], ref_scores[:k], results[:k]
        brackets = brackets[:k]
    n_par = _N_PARAMS[surface]
    init_evals = 1 if n_par == 1 else n_par + 1
    per_eval = 3 if detrend and n_par == 1 else 1
    n_runs = 2 * k if surface == "tilted-plane" else k
    evaluations += n_runs * per_eval * (init_evals + int(steps.max()) * _EVALS_PER_STEP[surface] + 1)
    shape_delta = float(detrend_px) * du_px if surface == "cylinder" and shape_detrend else 0.0
    if shape_delta > 0:
        # The radius is weakly determined by the plain score, which foliage in front biases (one scene: -10 %
        # with the axis 4.5 degrees off, while the detrended score prefers the true axis and a radius within 5 %):
        # refit all three parameters on the detrended score, from the best of a grid of axis angles and radii
        # about the plain fit (the detrended score is bumpy: Nelder-Mead from the plain fit alone stays there).
        d_shape = jnp.asarray(shape_delta, jnp.float32)
        y_grid = _cylinder_grid_start(images, cameras, view_s, alpha, jnp.asarray(ys, jnp.float32), brackets, aux,
                                      vn, mc, d_shape, measure=measure)
        evaluations += k * 3 * _CYL_GRID_SIZE
        ys2, sc2, res2, steps2 = _refine(
            images, cameras, view_s, alpha, y_grid, offsets * 0.5, brackets, aux, vn, mc, scale,
            jnp.asarray(shape_delta, jnp.float32), kind=surface, measure=measure, max_steps=int(max_steps),
            rtol=float(tol), atol=float(tol), detrend=True)
        ys, ref_scores, results = np.array(ys2), np.array(sc2), np.array(res2)
        steps = steps + np.array(steps2)
        evaluations += k * 3 * (init_evals + int(np.max(steps2)) * _EVALS_PER_STEP[surface] + 1)
    t_refined = time.perf_counter()

    peak_list, sources = [], []
    seen = set()
    for j in range(k):
        if starts[j][0] in seen:
            continue
        seen.add(starts[j][0])
        surf = _build_surface(surface, jnp.asarray(ys[j]), brackets[j], aux)
        surf = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), surf)
        depth = surface_depth(surf, cam_view, _centre_ray(cam_view, None))
        if not math.isfinite(depth):
            depth = surface_depth(surf, cam_view, ray)
        sc = float(ref_scores[j])
        peak_list.append(Peak(index=int(starts[j][0]), sweep_distance=float(1.0 / u[starts[j][0]]),
                              sweep_score=float(sweep_scores[starts[j][0]]), prominence=float(starts[j][1]),
                              distance=depth, score=sc, surface=surf,
                              converged=bool(results[j] == optx.RESULTS.successful._value),
                              steps=int(steps[j])))
        sources.append(j)
    order = sorted(range(len(peak_list)), key=lambda i: peak_list[i].distance)
    peak_list, sources = [peak_list[i] for i in order], [sources[i] for i in order]
    dists = np.array([p.distance for p in peak_list])
    scs = np.array([p.score if math.isfinite(p.score) else -np.inf for p in peak_list])
    chosen, reason = choose_peak(dists, scs, rule, ratio)
    if relative:
        reason += (f"; scores relative to the plain score (the detrended score {detrend_px:g} px divided by "
                   "the plain one)")
    if n_steps == int(max_sweep) and (u_near - u_far) / (step_px * du_px) + 1 > max_sweep:
        reason += f"; the sweep was capped at {max_sweep} planes ({(step_u / du_px):.2f} px per step)"
    best = peak_list[chosen]
    final_surface, final_distance, final_score = best.surface, best.distance, best.score
    polish_info = None
    p_setup = _polish_setup(recording, cam_view, roi, int(polish_pixels)) if polish else None
    if p_setup is not None and s == 1 and _same_intrinsics(p_setup[3], view_s):
        # The evaluation view is already the full-resolution view: the refinement did the polish's work.
        p_setup = None
    if p_setup is not None:
        j = sources[chosen]
        p_images, p_cams, p_alpha, p_view, crop = p_setup
        du_full = 1.0 / (f_full * aperture)
        half = max(float(polish_px) * du_full, 0.5 * step_u)  # at least half an evaluation-resolution step
        p_noise = view_noise if user_noise else _raw_view_noise(recording, view_index, cam_view, p_images, p_cams,
                                                                p_alpha)
        # Golden-section steps to shrink the window to 0.05 full-resolution pixels (0.618 per step).
        n_polish = max(4, int(math.ceil(math.log(0.05 * du_full / (2.0 * half)) / math.log(0.618))))
        delta_full = float(detrend_px) * du_full
        p_detrend = detrend or shape_delta > 0  # a cylinder refitted on the detrended score is polished on it
        du, p_score, p_result, p_steps = _polish(
            p_images, p_cams, p_view, p_alpha, jnp.asarray(ys[j]), brackets[j], aux, jnp.asarray(p_noise, jnp.float32),
            mc, jnp.asarray(delta_full, jnp.float32), jnp.asarray(half, jnp.float32), kind=surface, measure=measure,
            max_steps=n_polish, detrend=p_detrend, relative=relative)
        du = float(du)
        final_surface = _build_surface(surface, jnp.asarray(ys[j]), brackets[j] + du, aux)
        final_surface = jax.tree.map(lambda a: jnp.asarray(np.asarray(a)), final_surface)
        final_distance = surface_depth(final_surface, cam_view, _centre_ray(cam_view, None))
        if not math.isfinite(final_distance):
            final_distance = surface_depth(final_surface, cam_view, ray)
        final_score = float(p_score)
        evaluations += (3 if p_detrend else 1) * (int(p_steps) + 2)
        polish_info = {"shift_px": du / du_full, "window_px": half / du_full,
                       "detrend_px": float(detrend_px) if p_detrend else 0.0, "crop": list(crop),
                       "steps": int(p_steps), "score": final_score, "view_noise": float(p_noise),
                       "distance_before": best.distance}
    t_end = time.perf_counter()
    timings = {"prepare": t_prepared - t_start, "sweep": t_swept - t_prepared, "refine": t_refined - t_swept,
               "polish": t_end - t_refined, "total": t_end - t_start}
    return AutofocusResult(
        surface=final_surface, kind=surface, distance=final_distance, score=final_score,
        sweep_distances=1.0 / u, sweep_scores=sweep_scores, peaks=tuple(peak_list), chosen_peak=chosen,
        rule=rule, ratio=float(ratio), reason=reason, evaluations=int(evaluations), timings=timings,
        downsample=s, aperture=aperture, focal_px=f_s, step_inverse_distance=step_u, view_noise=float(view_noise),
        sweep_plain_scores=np.where(np.isfinite(sweep_plain), sweep_plain, -np.inf),
        detrend_px=float(detrend_px) if detrend else 0.0, measure=measure,
        polish=polish_info, relative=relative)


def result_to_dict(result: AutofocusResult) -> dict:
    """A JSON-ready description of an `AutofocusResult`."""
    from .._geometry.surfaces import surface_to_dict

    return {
        "distance": result.distance,
        "kind": result.kind,
        "surface": surface_to_dict(result.surface),
        "score": result.score,
        "evaluations": result.evaluations,
        "chosen_peak": result.chosen_peak,
        "rule": result.rule,
        "ratio": result.ratio,
        "reason": result.reason,
        "peaks": [{"index": p.index, "sweep_distance": p.sweep_distance, "sweep_score": p.sweep_score,
                   "prominence": p.prominence, "distance": p.distance, "score": p.score,
                   "surface": surface_to_dict(p.surface), "converged": p.converged, "steps": p.steps}
                  for p in result.peaks],
        "sweep": {"distances": [float(d) for d in result.sweep_distances],
                  "scores": [float(x) if math.isfinite(x) else None for x in result.sweep_scores],
                  "step_inverse_distance": result.step_inverse_distance},
        "downsample": result.downsample,
        "aperture_m": result.aperture,
        "focal_px": result.focal_px,
        "view_noise": result.view_noise,
        "timings": result.timings,
        "measure": result.measure,
        "detrend_px": result.detrend_px,
        "relative": result.relative,
        "sweep_plain_scores": [float(x) if math.isfinite(x) else None for x in result.sweep_plain_scores]
        if result.sweep_plain_scores is not None else None,
        "polish": result.polish,
    }
