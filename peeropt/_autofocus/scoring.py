"""Scores of focal surfaces: the coverage-corrected focus measure of their integral, and the detrended score
`s(u) - (s(u + delta) + s(u - delta)) / 2` (module docstring of `peeropt._autofocus.search`, step 2).

All functions are pure and traced inside the autofocus kernels (`sweep`, `refine`, `polish`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._integrate.api import integrate_arrays
from .measures import focus_measure
from .parameters import build_surface, inverse_distance

__all__ = ["score", "detrend", "detrended_score"]


def score(images, cameras, view, alpha, surface, view_noise, min_coverage, *, measure, extent=False):
    """The focus measure of the integral on `surface` (a batch of surfaces gives (B,) scores), on the pixels
    covered by at least `min_coverage` times the best-covered pixel's views (and at least one view).

    `extent`: multiply by the square root of the covered fraction of the view (curved surfaces, see below).
    """
    out = integrate_arrays(images, cameras, view, surface, alpha)

    def one(image, weight):
        # Relative coverage: only pixels that at least this fraction of the best-covered pixel's views see.
        threshold = jnp.maximum(1.0, min_coverage * jnp.max(weight))
        s = focus_measure(image, weight, measure=measure, min_weight=threshold, view_noise=view_noise)
        if extent:
            # A curved surface can shrink until only a sharp patch is hit (the measure is a mean over the hit
            # pixels): weighting by the fraction of pixels it covers makes the score a sum over the view.
            s = s * jnp.sqrt(jnp.mean((weight >= threshold).astype(s.dtype)))
        return s

    if out.weight.ndim == 3:
        return jax.vmap(one)(out.image, out.weight)
    return one(out.image, out.weight)


def detrend(s0, s_near, s_far, far_ok, relative=False):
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


def detrended_score(score_fn, kind, y, bracket, aux, delta, relative=False):
    """Detrended score of the surface of parameters `y`, from one focal stack of three shifted copies."""
    shifts = jnp.stack([jnp.zeros_like(delta), delta, -delta])
    surfaces = jax.vmap(lambda du: build_surface(kind, y, bracket, aux, du))(shifts)
    s = score_fn(surfaces)
    return detrend(s[0], s[1], s[2], inverse_distance(kind, y, bracket) - delta > 0, relative)
