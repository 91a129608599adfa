"""`refine_poses`: correct each image's pose so that the views agree on the focal surface.

Pipeline: resolve the view, the surface (autofocus when none is given) and the options; then per level, coarse
to fine: the level's images (`objective.make_level`), the surface points, the solver rounds with the gauge
imposed after each, the objective before and after; finally the corrected recording and the report.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._autofocus.geometry import sweep_geometry
from .._errors import OptionError, RecordingError, SurfaceError
from .._geometry.surfaces import Plane, Surface
from .._io.recordings import Recording
from .corrections import apply_corrections, bounds
from .depth import depth_points
from .objective import (
    Fit,
    Level,
    consistency,
    grey_transform,
    hard_masks,
    level_factors,
    make_level,
    sample_views,
    view_points,
)
from .options import AUTO_BOUNDED_OFF_SURFACE, RefinePosesOptions
from .report import RefineReport
from .solve import apply_gauge, consistency_round, refine_offset, sharpness, sharpness_solve

__all__ = ["refine_poses"]


def refine_poses(recording: Recording, surface: Surface | None = None, *,
                 options: RefinePosesOptions | None = None, progress: bool = False) -> tuple[Recording, RefineReport]:
    """Refine the camera poses of `recording` by focusing on `surface`.

    Args:
        recording: posed images (at least 3; masks, when present, keep occluders out of the objective).
        surface: the focal surface the views should agree on (view- or world-frame), or a stack of surfaces
            (`peeropt.stack_surfaces`: every layer counts, e.g. the target and an occluder layer, whose parallax
            tells a camera's rotation from its translation); None runs `peeropt.autofocus(recording,
            options.view)` for a fronto-parallel plane first.
        options: `RefinePosesOptions` (default: its defaults).
        progress: show a progress bar over the levels.

    Returns:
        (recording with corrected `T_world_camera`, RefineReport). Images, intrinsics, masks and names are kept.

    Raises:
        OptionError: a bad option; RecordingError: too few images; SurfaceError: a batched surface, or one the
        view does not see.
    """
    t0 = time.perf_counter()
    opts = options if options is not None else RefinePosesOptions()
    if not isinstance(opts, RefinePosesOptions):
        raise OptionError(f"options must be a RefinePosesOptions, got {type(opts).__name__}")
    view = _check_inputs(recording, opts)
    surface = _resolve_surface(recording, surface, view, opts)
    depth = _depth_mode(recording, surface, opts)
    # The depth sweep's aperture (the same at every level).
    aperture = sweep_geometry(recording, recording.camera(view))[0] if depth == "sweep" else 0.0
    bound = bounds(opts.max_translation, opts.max_rotation, opts.components)
    free = np.ones(len(recording), bool)  # the consistency solves every image; the gauge fixes the common part
    if opts.gauge == "view" and opts.objective == "sharpness":
        free[view] = False
    z = np.zeros((len(recording), 6))
    transform = grey_transform(recording, opts.exposure)  # the images' grey values (no copy of them)
    masks = hard_masks(recording.masks, opts.mask_threshold)  # once for every level
    before, after, converged, steps, off_surface = [], [], np.ones(len(recording), bool), 0, []
    timings = []
    factors = level_factors(recording, opts.levels)
    for k, factor in enumerate(_progress(factors, progress)):
        # The finest level is not blurred: its detail sets the precision.
        t_level = time.perf_counter()
        level = jax.block_until_ready(
            make_level(recording, transform, masks, view, factor, opts.blur_px if k < len(factors) - 1 else 0.0))
        times = {"factor": float(factor), "level": time.perf_counter() - t_level}
        z, surface, stats = _run_level(z, bound, free, level, recording, view, surface, opts, depth, aperture,
                                       times)
        opts = dataclasses.replace(opts, loss=stats[5])  # "auto" resolved at the first level, kept after it
        timings.append(times)
        off_surface.append(stats[4])
        before.append(stats[0])
        after.append(stats[1])
        converged, steps = stats[2], steps + stats[3]
    corr = bound * np.tanh(z)
    R, t = apply_corrections(recording.rotation, recording.translation, corr)
    out = recording.with_poses(R, t)
    report = _report(recording, opts, view, factors, before, after, corr, t - recording.translation, bound,
                     converged, steps, surface, time.perf_counter() - t0, depth, off_surface, timings)
    return out, report


def auto_loss(depth: str, off_surface: float) -> str:
    """The loss that `loss="auto"` takes: "geman-mcclure" where the depth sweep ran and moved at least
    `AUTO_BOUNDED_OFF_SURFACE` of the view's pixels off the surface (occluders in front of it and no masks: the
    bounded loss ignores what they leave), else "charbonnier" (on a clean high-contrast plane the bounded loss
    drops the misaligned edges that carry the alignment; docs/refine_poses.md)."""
    return "geman-mcclure" if depth == "sweep" and off_surface >= AUTO_BOUNDED_OFF_SURFACE else "charbonnier"


def _check_inputs(recording: Recording, opts: RefinePosesOptions) -> int:
    """The view index, after checking the recording is one that can be refined."""
    if not isinstance(recording, Recording):
        raise RecordingError(f"refine_poses needs a Recording, got {type(recording).__name__}")
    if len(recording) < 3:
        raise RecordingError(f"{recording.source or 'recording'}: pose refinement needs at least 3 images, "
                             f"got {len(recording)}")
    return recording._index(len(recording) // 2 if opts.view is None else opts.view)


AUTO_SWEEP_VIEWS = 20  # depth "auto" sweeps only recordings of at least this many images (see `_depth_mode`)


def _depth_mode(recording: Recording, surface: Surface, opts: RefinePosesOptions) -> str:
    """The depth mode run: "auto" resolved: "sweep" for a recording of at least `AUTO_SWEEP_VIEWS` images without
    masks on a single surface, else "surface". The sweep's cost compares half of the views per pixel; with few
    views, chance agreements at a wrong depth are common (8 views of a block texture on one plane, no occluders:
    the RMS translation error after refinement 1.2 -> 3.7-4.1 cm with the sweep; with 21 views 1.06-1.47 on the
    plane against 1.26-1.33 cm), while masks already keep the occluders out."""
    from .._integrate.api import _surface_batch

    stack = _surface_batch(surface) is not None
    if opts.depth == "sweep" and stack:
        raise OptionError("depth='sweep' takes one focal surface, not a stack (its layers are depths already): "
                          "use depth='surface'")
    if opts.depth != "auto":
        return opts.depth
    unmasked = recording.masks is None and not stack and not opts.refine_surface
    return "sweep" if unmasked and len(recording) >= AUTO_SWEEP_VIEWS else "surface"


def _resolve_surface(recording: Recording, surface, view: int, opts: RefinePosesOptions) -> Surface:
    if surface is None:
        from .._autofocus.search import autofocus

        surface = autofocus(recording, view, surface="plane").surface
    if not isinstance(surface, Surface):
        raise SurfaceError(f"surface must be a focal Surface (Plane, Cylinder, ...), got {type(surface).__name__}")
    from .._integrate.api import _surface_batch

    if opts.refine_surface and (not isinstance(surface, Plane) or _surface_batch(surface) is not None):
        raise OptionError(f"refine_surface refines one plane only, not a {type(surface).__name__}"
                          + (" stack" if _surface_batch(surface) is not None else ""))
    return surface


def _run_level(z, bound, free, level: Level, recording: Recording, view: int, surface: Surface, opts,
               depth: str, aperture: float, times: dict):
    """One level: (z, surface, (objective before, after, converged (N,), steps, the fraction of the surface's
    pixels the depth sweep moved off it (0 for depth "surface"), the loss used (`auto_loss` for "auto")));
    `aperture` (m) is the sweep's; `times` receives the seconds of the stages "depth", "objective" and "solve"."""
    from .._integrate.api import _surface_batch

    R_v, c_v = recording.rotation[view], recording.translation[view]
    layers = _surface_batch(surface) is not None
    pts, hit = view_points(surface, level, R_v, c_v, layers)
    if not bool(np.asarray(hit).any()):
        raise SurfaceError(f"the view (image {view}) does not see the focal surface {surface!r}")
    b = jnp.asarray(bound, jnp.float32)
    off = 0.0
    t = time.perf_counter()
    if depth == "sweep":
        pts, hit, off = depth_points(z, b, level, pts, hit, view, aperture, opts.depth_range,
                                     float(opts.depth_step_px), float(opts.depth_margin))
        pts, hit = jax.block_until_ready((pts, hit))
    times["depth"] = time.perf_counter() - t
    if opts.loss == "auto":
        opts = dataclasses.replace(opts, loss=auto_loss(depth, off))
    free_j = jnp.asarray(free)
    objective = lambda zz, p, h: _objective(zz, b, level, p, h, opts)  # noqa: E731
    t = time.perf_counter()
    before = objective(z, pts, hit)
    times["objective"] = time.perf_counter() - t
    t = time.perf_counter()
    steps = 0
    if opts.objective == "sharpness":
        res = sharpness_solve(z, b, free_j, level, pts, hit, opts.rtol, opts.atol, opts.max_steps)
        z = apply_gauge(np.asarray(res.z, np.float64), bound, opts.gauge, view)
        converged, steps = np.asarray(res.converged), int(np.asarray(res.steps)[0])
    else:
        for _ in range(opts.rounds):
            res = consistency_round(jnp.asarray(z, jnp.float32), b, free_j, level, pts, hit, _fit(opts),
                                    float(opts.rtol), float(opts.atol), int(opts.max_steps), float(opts.prior),
                                    opts.solver)
            z = apply_gauge(np.asarray(res.z, np.float64), bound, opts.gauge, view)
            converged, steps = np.asarray(res.converged), steps + int(np.asarray(res.steps).sum())
            if opts.refine_surface:
                distance = abs(float(np.asarray(surface.normal) @ (c_v if surface.frame == "world" else 0 * c_v))
                               - float(surface.offset))
                surface = refine_offset(z, b, level, surface, R_v, c_v, max(distance, 1e-3), _fit(opts))
                pts, hit = view_points(surface, level, R_v, c_v)
    times["solve"] = time.perf_counter() - t
    t = time.perf_counter()
    after = objective(z, pts, hit)
    times["objective"] += time.perf_counter() - t
    return z, surface, (before, after, converged, steps, off, opts.loss)


def _objective(z, bound, level: Level, pts, hit, opts) -> float:
    """The options' objective at corrections z (lower is better)."""
    zz = jnp.asarray(z, jnp.float32)
    if opts.objective == "consistency":
        return float(_consistency(zz, bound, level, pts, hit, _fit(opts)))
    return float(_negative_sharpness(zz, bound, level, pts, hit))


_consistency = eqx.filter_jit(consistency)


def _fit(opts: RefinePosesOptions) -> Fit:
    return Fit(float(opts.min_other_weight), float(opts.robust_scale), opts.loss, opts.template,
               opts.exposure == "match")


@eqx.filter_jit
def _negative_sharpness(z, bound, level: Level, pts, hit):
    v, w = sample_views(z, bound, level, pts, hit)
    W = jnp.sum(w, axis=0)
    return -sharpness(jnp.sum(v, axis=0) / jnp.where(W > 1e-6, W, 1.0), W)


def _progress(factors, progress: bool):
    if not progress:
        return factors
    from tqdm import tqdm

    return tqdm(factors, desc="refining poses", unit="level")


def _report(recording, opts, view, factors, before, after, corr, moved, bound, converged, steps, surface,
            seconds, depth="surface", off_surface=(), timings=()) -> RefineReport:
    safe = np.where(bound > 0, bound, np.inf)
    at_bound = np.any(np.abs(corr) > opts.bound_fraction * safe[None, :], axis=1)
    not_conv = tuple(int(i) for i in np.flatnonzero(~np.asarray(converged)))
    return RefineReport(
        objective=opts.objective, dof=opts.dof, gauge=opts.gauge, view=view, levels=tuple(factors),
        objective_before=tuple(float(v) for v in before), objective_after=tuple(float(v) for v in after),
        corrections=corr, translation_m=np.asarray(moved, np.float64),
        rotation=np.linalg.norm(corr[:, 3:], axis=1), at_bound=tuple(int(i) for i in np.flatnonzero(at_bound)),
        not_converged=not_conv,
        solver="successful" if not not_conv else f"{len(not_conv)} of {len(recording)} images did not converge",
        steps=int(steps), surface=surface, names=recording.names, seconds=float(seconds), depth=depth,
        off_surface=tuple(float(v) for v in off_surface), timings=tuple(timings), loss=opts.loss,
    )
