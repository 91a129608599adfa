"""The polish: the chosen surface moved along the view axis at full resolution (module docstring of
`peeropt._autofocus.search`, step 6)."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import optimistix as optx

from .._geometry.cameras import Camera
from .._geometry.surfaces import Surface
from .._io.recordings import Recording
from .evaluation import polish_setup, raw_view_noise, same_intrinsics
from .geometry import view_distance
from .options import AutofocusOptions
from .parameters import build_surface, built_surface
from .scoring import detrended_score, score

__all__ = ["Polished", "polish_window", "polish_peak"]


@dataclasses.dataclass(frozen=True)
class Polished:
    """The polished surface, its distance (m along the view axis at the image centre), its score at the polish
    resolution, the `AutofocusResult.polish` record and the integrals computed."""

    surface: Surface
    distance: float
    score: float
    info: dict
    evaluations: int


@functools.partial(jax.jit, static_argnames=("kind", "measure", "max_steps", "detrend", "relative"))
def _polish(images, cameras, view, alpha, y, bracket, aux, view_noise, min_coverage, delta, half_width, *,
            kind, measure, max_steps, detrend, relative=False):
    """Move a fitted surface along the view axis: golden-section search of the shift du in [-w, w] (inverse
    distance) on the (detrended) score at the polish resolution. Returns (du, score, converged, steps)."""

    def score_fn(surface):
        return score(images, cameras, view, alpha, surface, view_noise, min_coverage, measure=measure,
                     extent=kind in ("cylinder", "half-sphere"))

    def objective(t, args):
        # Shifting the bracket moves the encoded inverse distance by du for every kind (u = lo + a (hi - lo)),
        # and the far-side test of the detrended score sees the shifted value.
        br = bracket + (2.0 * jnp.clip(t, 0.0, 1.0) - 1.0) * half_width
        if detrend:
            s = detrended_score(score_fn, kind, y, br, aux, delta, relative)
        else:
            s = score_fn(build_surface(kind, y, br, aux))
        return -s

    # The window is narrowed a fixed number of times (`max_steps`, chosen by the caller for the wanted
    # precision); zero tolerances keep a flat score from stopping it early.
    solver = optx.GoldenSearch(rtol=0.0, atol=0.0)
    options = {"lower": jnp.asarray(0.0), "upper": jnp.asarray(1.0)}
    sol = optx.minimise(objective, solver, jnp.asarray(0.5), None, options=options, max_steps=max_steps,
                        throw=False)
    t = sol.value
    return ((2.0 * jnp.clip(t, 0.0, 1.0) - 1.0) * half_width, -objective(t, None),
            sol.result == optx.RESULTS.successful, sol.stats["num_steps"])


def polish_window(polish_px: float, du_full: float, step_u: float) -> tuple[float, int]:
    """(half-width of the shift window in 1 / m, golden-section steps): `polish_px` full-resolution pixels of
    disparity (`du_full` 1 / m each), at least half an evaluation step `step_u`; enough steps to shrink the
    window to 0.05 full-resolution pixels (0.618 per step), at least 4."""
    half = max(float(polish_px) * du_full, 0.5 * step_u)
    n_steps = max(4, int(math.ceil(math.log(0.05 * du_full / (2.0 * half)) / math.log(0.618))))
    return half, n_steps


def polish_peak(recording: Recording, view: Camera, view_index: int | None, roi, eval_view: Camera, y, bracket,
                aux: dict, *, kind: str, measure: str, options: AutofocusOptions, detrended: bool, focal_px: float,
                aperture: float, step_u: float, distance_before: float) -> Polished | None:
    """Polish the fitted surface of parameters `y` (bracket (2,), 1 / m) on a centred full-resolution crop.

    `eval_view` is the evaluation view (no polish when it is already the crop: the refinement did the work);
    `detrended`: polish on the detrended score (offset `options.detrend_px` full-resolution pixels);
    `focal_px`: the full-resolution focal length; `aperture` (m); `step_u` the sweep step (1 / m).
    Returns None when there is nothing to polish.
    """
    if not options.polish:
        return None
    p_images, p_cams, p_alpha, p_view, crop = polish_setup(recording, view, roi, options.polish_pixels)
    if same_intrinsics(p_view, eval_view):
        return None
    du_full = 1.0 / (focal_px * aperture)
    half, n_steps = polish_window(options.polish_px, du_full, step_u)
    p_noise = options.view_noise
    if p_noise is None:
        p_noise = raw_view_noise(recording, view_index, p_images, p_alpha)
    du, p_score, _, p_steps = _polish(
        p_images, p_cams, p_view, p_alpha, jnp.asarray(y), bracket, aux, jnp.asarray(p_noise, jnp.float32),
        jnp.asarray(options.min_coverage, jnp.float32), jnp.asarray(options.detrend_px * du_full, jnp.float32),
        jnp.asarray(half, jnp.float32), kind=kind, measure=measure, max_steps=n_steps, detrend=detrended,
        relative=options.relative)
    du = float(du)
    surface = built_surface(kind, y, bracket + du, aux)
    distance = view_distance(surface, view, aux["ray"])
    info = {"shift_px": du / du_full, "window_px": half / du_full,
            "detrend_px": float(options.detrend_px) if detrended else 0.0, "crop": list(crop), "steps": int(p_steps),
            "score": float(p_score), "view_noise": float(p_noise), "distance_before": distance_before}
    evaluations = (3 if detrended else 1) * (int(p_steps) + 2)
    return Polished(surface=surface, distance=distance, score=float(p_score), info=info, evaluations=evaluations)
