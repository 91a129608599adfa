"""The solvers of one level: per-image damped Gauss-Newton (or optimistix Levenberg-Marquardt) against the
other views (consistency), or BFGS on the
integral's sharpness over every correction at once; the gauge; the optional plane offset refinement.

Consistency alternates two steps, each lowering `objective.consistency`: the template (for each image, the mean
of the other views' samples at the current corrections), then for every image independently (`jax.vmap`) the
6-parameter least-squares fit of its samples to its template. Per image the Jacobian has six columns, so a step
costs one sampling of one image with six tangents, and all images run in one batched solve. The damped
Gauss-Newton loop is the default: on 8 views of 64 x 48 pixels one round ran 11 times faster warm than
`optx.LevenbergMarquardt` under `jax.vmap` (0.08 s against 0.87 s on 2 CPU cores; the batched while loop and
the materialised QR cost) and compiled in half the time; `solver="levenberg-marquardt"` keeps the optimistix
one.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._autofocus.measures import focus_measure
from .._geometry.surfaces import Plane
from .corrections import from_corrections, to_corrections
from .objective import Fit, Level, _sample_one, consistency, residuals, sample_views, template, view_points

__all__ = ["RoundResult", "consistency_round", "sharpness", "sharpness_solve", "apply_gauge", "refine_offset"]


class RoundResult(NamedTuple):
    """z (N, 6) after the round; converged (N,) bool; steps (N,) solver steps."""

    z: jax.Array
    converged: jax.Array
    steps: jax.Array


@eqx.filter_jit
def consistency_round(z, bound, free_images, level: Level, pts, hit, fit: Fit, rtol: float, atol: float,
                      max_steps: int, prior: float, solver: str) -> RoundResult:
    """One template update and one per-image least-squares solve; images not in `free_images` (N,) keep their z.

    `prior` adds the residuals `prior * sqrt(P) * tanh(z)` (P the image's surface pixels): a weak pull of each
    correction towards 0, in units of its bound, which picks the smallest correction along directions the
    data do not determine (on one plane, a shift of the camera and a turn that move the image alike).
    `solver`: "gauss-newton" (`damped_gauss_newton`) or "levenberg-marquardt" (`optx.LevenbergMarquardt`)."""
    v, w = sample_views(z, bound, level, pts, hit)
    t = template(v, w, fit.min_other_weight, fit.template)

    def fn(z_i, args):
        src, alpha, A, b, K, mean, valid = args
        value, weight = _sample_one(z_i, bound, src, alpha, A, b, K, pts, hit, level.width, level.height)
        r = residuals(value, weight, mean, valid, fit)
        return jnp.concatenate([r, (prior * jnp.sqrt(jnp.float32(r.shape[0]))) * jnp.tanh(z_i)])

    def solve(z0, args):
        if solver == "gauss-newton":
            return damped_gauss_newton(fn, z0, args, max_steps, rtol, atol)
        sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=rtol, atol=atol), z0, args=args,
                                 max_steps=max_steps, throw=False)
        return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

    args = (level.images, level.alpha, level.A, level.b, level.K, t.mean, t.valid)
    in_axes = ((0, None if level.alpha is None else 0, 0, 0, 0, 0, 0),)
    z_new, ok, steps = jax.vmap(solve, in_axes=(0,) + in_axes)(z, args)
    keep = free_images[:, None]
    return RoundResult(jnp.where(keep, z_new, z), ok | ~free_images, jnp.where(free_images, steps, 0))


def damped_gauss_newton(fn, z0, args, max_steps: int, rtol: float, atol: float):
    """Minimise |fn(z, args)|^2 over a small z (6,) by Gauss-Newton steps damped Levenberg-Marquardt style: a
    step that raises the cost is refused and the damping raised tenfold, an accepted one lowers it threefold.
    The residuals and their Jacobian (six columns) come from one `jax.linearize` at each tried point: one
    sampling of the image (and six tangents) per step, where evaluating the residuals, the Jacobian and the tried
    point apart took three. Only the cost and the 6 x 6 normal equations are kept with the point when the step is
    accepted. On an H100 at 300 x 1080^2 (BENCHMARKS.md) the finest level's solve took 8.5 s warm when the loop
    kept the residuals and the Jacobian, 0.8 s with the two products J^T J and J^T r, and 8.5 s again with one
    full-precision product of [J | r] (P, 7) (whether the concatenation or the precision cost that was not
    established). The products take the backend's default precision; the cost that accepts or refuses a step is
    a plain sum of squares.

    Returns (z, converged: the last accepted step moved no component by more than atol + rtol |z|, steps)."""
    eye = jnp.eye(z0.shape[0], dtype=z0.dtype)

    def normal_equations(z):
        """(cost |r|^2, J^T J (6, 6), J^T r (6,)) at z: only these leave the linearisation, so the (P, 6)
        Jacobian is neither kept in the loop's state nor selected between steps (at 300 x 540^2 pixels it is
        2.1 GB a step)."""
        r, tangent = jax.linearize(lambda zz: fn(zz, args), z)
        J = jax.vmap(tangent, out_axes=1)(eye)
        return jnp.sum(r * r), J.T @ J, J.T @ r

    def step(_, state):
        z, cost, JtJ, g, lam, moved, taken = state
        damp = lam * (jnp.trace(JtJ) / z.shape[0] + 1e-12)
        dz = -jnp.linalg.solve(JtJ + damp * eye + 1e-12 * eye, g)
        dz = jnp.clip(dz, -0.5, 0.5)  # at most half a bound's tanh unit per step
        cost_new, JtJ_new, g_new = normal_equations(z + dz)
        better = cost_new <= cost
        z = jnp.where(better, z + dz, z)
        moved = jnp.where(better, jnp.max(jnp.abs(dz) - rtol * jnp.abs(z)), moved)
        return (z, jnp.where(better, cost_new, cost), jnp.where(better, JtJ_new, JtJ), jnp.where(better, g_new, g),
                jnp.where(better, lam / 3.0, lam * 10.0), moved, taken + better.astype(jnp.int32))

    init = (z0, *normal_equations(z0), jnp.asarray(1e-3, z0.dtype), jnp.asarray(jnp.inf, z0.dtype), jnp.int32(0))
    z, _, _, _, _, moved, taken = jax.lax.fori_loop(0, max_steps, step, init)
    return z, moved <= atol, jnp.int32(max_steps)


def apply_gauge(z: np.ndarray, bound: np.ndarray, gauge: str, view: int) -> np.ndarray:
    """z with the gauge imposed on its corrections: the view's subtracted from every image's ("view": the view
    image keeps its pose) or their mean ("mean"). A common correction of every camera moves every image alike
    on the surface (exactly for shifts parallel to a plane, to first order otherwise), so the consistency
    solves all images and the gauge removes the common part: aligning each image to the others alone would
    remove a common error only slowly (by about 1 / (N - 1) of it per round)."""
    corr = np.asarray(bound) * np.tanh(np.asarray(z, np.float64))
    common = corr[view] if gauge == "view" else corr.mean(axis=0)
    out = from_corrections(corr - common[None, :], bound)
    if gauge == "view":
        out[view] = 0.0
    return out


def sharpness(image, weight):
    """The Tenengrad of an integral (h, w) and its weight, summed over the layers of a stack (K, h, w)."""
    one = lambda i, w: focus_measure(i, w, measure="teng", min_weight=1.0, noise_correction=False)  # noqa: E731
    return one(image, weight) if image.ndim == 2 else jnp.sum(jax.vmap(one)(image, weight))


@eqx.filter_jit
def _sharpness_solve(z, bound, free_images, level: Level, pts, hit, rtol: float, atol: float, max_steps: int):
    def loss(y, _):
        zz = jnp.where(free_images[:, None], y, 0.0)
        v, w = sample_views(zz, bound, level, pts, hit)
        W = jnp.sum(w, axis=0)
        image = jnp.sum(v, axis=0) / jnp.where(W > 1e-6, W, 1.0)
        return -sharpness(image, W)

    sol = optx.minimise(loss, optx.BFGS(rtol=rtol, atol=atol), z, max_steps=max_steps, throw=False)
    return jnp.where(free_images[:, None], sol.value, 0.0), sol.result == optx.RESULTS.successful, \
        sol.stats["num_steps"]


def sharpness_solve(z, bound, free_images, level: Level, pts, hit, rtol, atol, max_steps) -> RoundResult:
    """Maximise the Tenengrad of the level's integral over every image's correction at once (`optx.BFGS`)."""
    z_new, ok, steps = _sharpness_solve(jnp.asarray(z, jnp.float32), bound, free_images, level, pts, hit,
                                        float(rtol), float(atol), int(max_steps))
    n = z_new.shape[0]
    return RoundResult(z_new, jnp.broadcast_to(ok, (n,)), jnp.broadcast_to(steps, (n,)))


@eqx.filter_jit
def _offset_solve(z, bound, level: Level, surface: Plane, R_view, c_view, scale_m, fit: Fit, max_steps: int):
    def loss(s, _):
        moved = Plane(surface.normal, surface.offset + scale_m * s[0], surface.frame)
        pts, hit = view_points(moved, level, R_view, c_view)
        return consistency(z, bound, level, pts, hit, fit)

    sol = optx.minimise(loss, optx.BFGS(rtol=1e-5, atol=1e-7), jnp.zeros(1, jnp.float32), max_steps=max_steps,
                        throw=False)
    return sol.value[0]


def refine_offset(z, bound, level: Level, surface: Plane, R_view, c_view, distance_m: float, fit: Fit) -> Plane:
    """The plane moved along its normal to the offset that minimises the consistency at the corrections z
    (`optx.BFGS` on the shift in units of the view's distance to the plane)."""
    s = _offset_solve(jnp.asarray(z, jnp.float32), bound, level, surface, jnp.asarray(R_view, jnp.float32),
                      jnp.asarray(c_view, jnp.float32), jnp.float32(distance_m), fit, 20)
    return Plane(surface.normal, surface.offset + jnp.float32(distance_m) * s, surface.frame)


def corrections_of(z, bound) -> np.ndarray:
    """(N, 6) float64 corrections of z."""
    return np.asarray(to_corrections(jnp.asarray(z, jnp.float32), jnp.asarray(bound, jnp.float32)), np.float64)
