"""Refinement of the sweep's peaks: one vmapped optimistix solve over all starts (module docstring of
`peeropt._autofocus.search`, step 4), with the coarse grids that seed the tilted-plane fit and the detrended
cylinder refit."""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .evaluation import Evaluation
from .parameters import EVALS_PER_STEP, N_PARAMS, build_surface, initial_starts
from .peaks import peak_brackets
from .scoring import detrended_score, score

__all__ = ["Refinement", "refine_aux", "start_points", "refine_peaks", "refit_cylinder"]

_TILT_GRID_DEG = (-30.0, -15.0, 0.0, 15.0, 30.0)
_TILT_GRID_SIZE = len(_TILT_GRID_DEG) ** 2
_CYL_GRID_ANGLE_DEG = (-8.0, -4.0, 0.0, 4.0, 8.0)
_CYL_GRID_RADIUS = (0.8, 0.9, 1.0, 1.1, 1.25)
_CYL_GRID_SIZE = len(_CYL_GRID_ANGLE_DEG) * len(_CYL_GRID_RADIUS)


@dataclasses.dataclass(frozen=True)
class Refinement:
    """The refined starts.

    Attributes:
        starts: K (sweep index, prominence) of the starts (repeated peaks included).
        ys: (K, ...) solver parameters (`peeropt._autofocus.parameters`); brackets: (K, 2) their
            inverse-distance brackets (1 / m).
        scores: (K,) scores of the refined surfaces; converged: (K,) whether each solve reported
            `optx.RESULTS.successful`; steps: (K,) solver steps (summed over a refit).
        offsets: (n,) the initial simplex steps (None for one parameter); scale: the objective's score scale.
        detrended: whether `scores` are detrended scores.
        evaluations: integrals the refinement computed.
    """

    starts: list
    ys: np.ndarray
    brackets: jax.Array
    scores: np.ndarray
    converged: np.ndarray
    steps: np.ndarray
    offsets: jax.Array | None
    scale: jax.Array
    detrended: bool
    evaluations: int


def refine_aux(aux0: dict, u: np.ndarray, index: np.ndarray, *, view_width: int, focal_px: float,
               radius: float | None, max_tilt_deg: float) -> dict:
    """`aux0` with the radius / scale start "r0" (m: `radius`, or the median half-width of the view's
    footprint at the peaks' distances 1 / u[index]) and the tilt bound "max_tilt" (radians)."""
    half_width = (1.0 / u[index]) * 0.5 * view_width / focal_px
    r0 = float(np.median(half_width)) if radius is None else float(radius)
    return dict(aux0, r0=jnp.asarray(r0, jnp.float32), max_tilt=jnp.asarray(math.radians(max_tilt_deg), jnp.float32))


def start_points(kind: str, u: np.ndarray, index: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Solver starts (K, ...) at the sweep peaks u[index] inside their brackets (lo, hi), and the initial
    simplex steps (None for one parameter). One parameter: t = (u_peak - lo) / (hi - lo); more: the first
    parameter is logit(t) (t clipped to [0.05, 0.95]), the others start at 0 (no tilt, r0, vertical axis)."""
    y0, offsets = initial_starts(kind, len(index))
    t0 = (u[index] - lo) / np.maximum(hi - lo, 1e-30)
    if kind in ("plane", "world-plane"):
        return jnp.asarray(np.where(hi > lo, t0, 0.5), jnp.float32), offsets
    t0 = np.clip(np.where(hi > lo, t0, 0.5), 0.05, 0.95)
    return y0.at[:, 0].set(jnp.asarray(np.log(t0 / (1 - t0)), jnp.float32)), offsets


@functools.partial(jax.jit, static_argnames=("kind", "measure", "max_steps", "rtol", "atol", "detrend", "relative"))
def _refine(images, cameras, view, alpha, y0, offsets, brackets, aux, view_noise, min_coverage, scale, delta, *,
            kind, measure, max_steps, rtol, atol, detrend, relative=False):
    """Vmapped multi-start refinement: (y (K, ...), score (K,), converged (K,), steps (K,))."""

    def score_fn(surface):
        return score(images, cameras, view, alpha, surface, view_noise, min_coverage, measure=measure,
                     extent=kind in ("cylinder", "half-sphere"))

    def objective(y, bracket):
        if detrend:
            s = detrended_score(score_fn, kind, y, bracket, aux, delta, relative)
        else:
            # The shape parameters are fitted on the plain score (three integrals per evaluation would triple
            # the cost); the polish then moves the fitted shape along the view axis on the detrended score.
            s = score_fn(build_surface(kind, y, bracket, aux))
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
        return y, -objective(y, bracket) * scale, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

    return jax.vmap(solve)(y0, brackets)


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
        surfaces = jax.vmap(lambda y: build_surface("tilted-plane", y, bracket, aux))(ys)
        s = score(images, cameras, view, alpha, surfaces, view_noise, min_coverage, measure=measure)
        s = jnp.where(jnp.isfinite(s), s, -jnp.inf)
        return ys[jnp.argmax(s)]

    return jax.lax.map(lambda a: one(*a), (y0, brackets))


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
        return score(images, cameras, view, alpha, surface, view_noise, min_coverage, measure=measure, extent=True)

    def one(y, bracket):
        angle = 0.5 * math.pi * jnp.tanh(y[2]) + ga
        y_angle = jnp.arctanh(jnp.clip(angle / (0.5 * math.pi), -0.999, 0.999))
        cand = jnp.stack([jnp.broadcast_to(y[0], ga.shape), y[1] + gr, y_angle], -1)
        s = jax.vmap(lambda c: detrended_score(score_fn, "cylinder", c, bracket, aux, delta))(cand)
        s = jnp.where(jnp.isfinite(s), s, -jnp.inf)
        return cand[jnp.argmax(s)]

    return jax.lax.map(lambda a: one(*a), (ys, brackets))


def _solve_evaluations(kind: str, n_runs: int, steps: np.ndarray, detrend: bool) -> int:
    """Integrals of `n_runs` vmapped solves that took at most max(steps) steps: the initial point or simplex,
    every step's evaluations and the final scoring, three times over for a detrended score."""
    n_par = N_PARAMS[kind]
    init_evals = 1 if n_par == 1 else n_par + 1
    per_eval = 3 if detrend else 1
    return n_runs * per_eval * (init_evals + int(np.max(steps)) * EVALS_PER_STEP[kind] + 1)


def _keep_better_run(k: int, ys, scores, converged, steps):
    """Of two runs per peak (starts j and k + j), keep the better scoring one; steps: the larger of the two."""
    second = np.where(np.nan_to_num(scores[k:], nan=-np.inf) > np.nan_to_num(scores[:k], nan=-np.inf))[0]
    for a in (ys, scores, converged, steps):
        a[second] = a[k + second]
    return ys[:k], scores[:k], converged[:k], np.maximum(steps[:k], steps[k:])


def refine_peaks(ev: Evaluation, kind: str, u: np.ndarray, sweep_scores: np.ndarray, starts: list, aux: dict, *,
                 delta: float, max_steps: int | None, tol: float, relative: bool = False) -> Refinement:
    """Refine the K `starts` (sweep index, prominence) of the sweep `u` (near to far) at once.

    The score is detrended with offset `delta` (1 / m) when `delta` > 0 (relative when `relative`), plain
    otherwise; it is divided by the best sweep score so that `tol` is relative. "tilted-plane" runs twice per
    start, from zero tilt and from the best of a coarse tilt grid, and keeps the better run.
    `max_steps` None: 40 for one parameter, 150 for more.
    """
    k = len(starts)
    index = np.array([p[0] for p in starts])
    lo, hi = peak_brackets(u, index)
    brackets = jnp.asarray(np.stack([lo, hi], -1), jnp.float32)
    y0, offsets = start_points(kind, u, index, lo, hi)
    evaluations = 0
    if kind == "tilted-plane":
        # Coarse tilt grid at each start's sweep distance: the Nelder-Mead run from zero tilt can leave a tilt
        # at its start (one 25-degree scene stayed 13.7 degrees off), so it also starts from the best grid tilts;
        # it is also run from zero tilt (the better run of each peak is kept).
        y_grid = _tilt_grid_start(*ev.arrays, y0, brackets, aux, ev.view_noise, ev.min_coverage, measure=ev.measure)
        y0, brackets = jnp.concatenate([y0, y_grid]), jnp.concatenate([brackets, brackets])
        evaluations += k * _TILT_GRID_SIZE
    if max_steps is None:
        max_steps = 40 if N_PARAMS[kind] == 1 else 150
    best_sweep = float(np.max(sweep_scores)) if np.isfinite(sweep_scores).any() else 1.0
    scale = jnp.asarray(max(abs(best_sweep), 1e-12), jnp.float32)
    out = _refine(*ev.arrays, y0, offsets if offsets is not None else jnp.ones((1,)), brackets, aux, ev.view_noise,
                  ev.min_coverage, scale, jnp.asarray(delta, jnp.float32), kind=kind, measure=ev.measure,
                  max_steps=int(max_steps), rtol=float(tol), atol=float(tol), detrend=delta > 0, relative=relative)
    ys, scores, converged, steps = (np.array(a) for a in out)
    if kind == "tilted-plane":
        ys, scores, converged, steps = _keep_better_run(k, ys, scores, converged, steps)
        brackets = brackets[:k]
    n_runs = 2 * k if kind == "tilted-plane" else k
    evaluations += _solve_evaluations(kind, n_runs, steps, delta > 0)
    return Refinement(starts=list(starts), ys=ys, brackets=brackets, scores=scores, converged=converged, steps=steps,
                      offsets=offsets, scale=scale, detrended=delta > 0, evaluations=evaluations)


def refit_cylinder(ev: Evaluation, fit: Refinement, aux: dict, *, delta: float, max_steps: int | None,
                   tol: float) -> Refinement:
    """Refit cylinders on the detrended score (offset `delta`, 1 / m), from the best of a grid of axis angles
    and radii about each plain fit, with half the initial simplex.

    The radius is weakly determined by the plain score, which foliage in front biases (one scene: -10 % with
    the axis 4.5 degrees off, while the detrended score prefers the true axis and a radius within 5 %); the
    detrended score is bumpy, so Nelder-Mead from the plain fit alone stays there.
    """
    k = len(fit.starts)
    d_shape = jnp.asarray(delta, jnp.float32)
    y_grid = _cylinder_grid_start(*ev.arrays, jnp.asarray(fit.ys, jnp.float32), fit.brackets, aux, ev.view_noise,
                                  ev.min_coverage, d_shape, measure=ev.measure)
    max_steps = 150 if max_steps is None else max_steps
    out = _refine(*ev.arrays, y_grid, fit.offsets * 0.5, fit.brackets, aux, ev.view_noise, ev.min_coverage, fit.scale,
                  d_shape, kind="cylinder", measure=ev.measure, max_steps=int(max_steps), rtol=float(tol),
                  atol=float(tol), detrend=True)
    ys, scores, converged, steps = (np.array(a) for a in out)
    evaluations = k * 3 * _CYL_GRID_SIZE + _solve_evaluations("cylinder", k, steps, True)
    return dataclasses.replace(fit, ys=ys, scores=scores, converged=converged, steps=fit.steps + steps,
                               detrended=True, evaluations=fit.evaluations + evaluations)
