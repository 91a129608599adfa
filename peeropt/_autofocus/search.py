"""Autofocus: find the focal surface that makes the target sharpest.

Method (docs/conventions.md for the frames). Three searches (`AutofocusOptions.search`): "layers" (default; the
sharpness search when no layer stands out), "sharpness", and "combined", which runs the two below and returns the
farther result (`combine`: both err mostly by returning an occluder in front of the target; a sharpness result at
infinity is not taken; the default until the layers search sampled the images at up to 512 x 512, when it became
the better of the two alone: 76 against 74 of the 100 tuning scenes); the shape kinds use "sharpness".

**"layers".** The scene's depth layers from cross-view consistency (`peeropt._autofocus.layers`): planes
`layers.STEP_PX` (half a pixel) of disparity apart over the sweep range below, on the images that the sweep compares
downsampled to at most `layers.LAYER_SOURCE_PIXELS` pixels, seen from a strided grid of the view's pixels
(`layers.strided_view`, at most max(`layers.LAYER_PIXELS`, `max_pixels`) of them: the samples keep the images' fine
detail, where a faint target's dip is, at the cost of fewer pixels); per pixel and plane the tight spread of a quarter
of the views' samples (behind a partial occluder the views that see the target still agree), per pixel the dips of that
spread along the sweep, and the mean dip vote per plane; layers are the vote curve's significant peaks. Layers within
`layers.SURFACE_PX` of disparity of each other are one surface (`layers.surfaces`: one surface dips over a range of
planes), represented by its most significant layer. The rule picks one: "farthest" (default) the farthest surface with
at least `layers.INFINITY_PX` of disparity (nearer layers are occluders in front of it; content fixed in the image
agrees best at infinity), "nearest", or "best" (the most significant layer). The chosen layer is then located at full
resolution by the same vote on a centred crop of max(`polish_pixels`, `LAYER_POLISH_PIXELS`) pixels
(`layers.polish_layer`, which reads only the window of each compared image that its samples reach,
`layers.source_crops`). With `split=True` and the rule "farthest", a second detector runs over the same planes: the
split-aperture agreement (`peeropt._autofocus.split`: the views split into two halves across the aperture, each half
integrated on every plane at up to `split.SPLIT_PIXELS` pixels, the halves' fine detail correlated per window, as
phase-detection autofocus compares two half-aperture images); its farthest layer with at least `layers.INFINITY_PX`
of disparity and `SPLIT_MIN_SIGNIFICANCE` robust sd is taken when it lies more than `layers.SURFACE_PX` beyond the
consistency choice (the consistency layers are then occluders in front of it), at its sub-plane peak and without the
consistency polish. Why: averaging half the views before comparing lifts a faint target's detail above the noise that
hides its consistency dip (the tuning scenes: 75 -> 82 of 100). Off by default: on the demo scene at 300 x 1080^2 it
takes false layers far behind the target (docs/autofocus_eval.md). Only the plane kinds ("plane", "world-plane") use
the layers search: the shape kinds ("tilted-plane", "cylinder", "half-sphere", "dem") keep the sharpness search
(started from the layer alone, a tilt of 15 / -25 degrees ran to the tilt bound). Why: on the independent evaluation
set (docs/autofocus_eval.md) occluders in front of the target were sharper than the target in three scenes of four,
and the sharpness search below returned them. When no layer stands out, and for the shape kinds, the sharpness search
runs as below.

**"sharpness".**

0. Image-fixed content. A `static_mask` is applied to every image; then, with `fixed_content=True`, pixels
   whose content stays at one place while the scene moves (a burnt-in date stamp, dead pixels, lens dirt:
   `peeropt.image_fixed_mask`) are dropped from every image. Such content does not move between views, so it
   is sharp on the plane at infinity and pulls a sweep's far end up (a stamp made the default call return
   2343 m for a target at 7.9 m on the independent evaluation set). More than half of the image found fixed
   means there is no motion to tell it from the scene: then nothing is dropped. Off by default: on the
   independent evaluation sets it removed most far results of stamped scenes (7 -> 3 and 5 -> 3 beyond 1.5 x
   the target) but not the misses (15 % and 16 % within the depth of field either way), and edges parallel to
   a line of cameras do not move either, so they are taken for fixed content (10 % of one scene's pixels).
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
   `throw=False`, success read as `sol.result == optx.RESULTS.successful`). Inverse distance is searched inside
   the peak's bracket `[u_(i-1), u_(i+1)]` (clipped to the sweep range); bounded parameters are reparameterised:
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

The pipeline is a short sequence of stages, each a module named after its concept: `options` (the frozen
`AutofocusOptions`), `evaluation` (the evaluation view), `sweep` (range and scores), `peaks` (peaks, starts and
the choice rule), `refine` (the vmapped solve), `polish` and `result`; `scoring` and `parameters` hold what the
stages' kernels share.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import SurfaceError
from .._geometry.cameras import Camera
from .._integrate.api import resolve_view
from .._io.masks import image_fixed_mask
from .._io.recordings import Recording, _on_device
from .errors import AutofocusError
from .evaluation import (
    Evaluation,
    cropped_view,
    downsampled_view_noise,
    evaluation_scale,
    evaluation_setup,
    polish_setup,
)
from .geometry import centre_ray, surface_depth, sweep_geometry, view_distance
from .layers import (
    INFINITY_PX,
    LAYER_PIXELS,
    LAYER_SOURCE_PIXELS,
    STEP_PX,
    SURFACE_PX,
    choose_layer,
    layer_sweep,
    polish_layer,
    strided_view,
    sweep_views,
    with_roles,
)
from .options import KINDS, LAYER_KINDS, PLANE_KINDS, RULES, AutofocusOptions
from .parameters import dem_aux
from .peaks import choose_peak, find_peaks, peak_starts
from .polish import polish_peak
from .refine import refine_aux, refine_peaks, refit_cylinder
from .result import AutofocusResult, Peak, build_peaks, result_to_dict
from .roi import check_roi
from .split import peak_offset, split_sweep
from .sweep import SweepRange, sweep, sweep_plane, sweep_range

__all__ = ["AutofocusResult", "AutofocusOptions", "AutofocusError", "Peak", "autofocus", "KINDS", "RULES",
           "sweep_geometry", "surface_depth", "find_peaks", "choose_peak", "result_to_dict",
           # the pipeline's stages
           "resolve_options", "resolve_target", "view_aux", "Prepared", "prepare", "refine", "choose",
           "without_fixed_content"]


def resolve_options(options: AutofocusOptions | None, overrides: dict) -> AutofocusOptions:
    """`options` (default `AutofocusOptions()`) with the keyword `overrides` replaced (and checked again).

    Raises:
        TypeError: `options` is not an `AutofocusOptions`, or an override names no option.
    """
    if options is None:
        options = AutofocusOptions()
    elif not isinstance(options, AutofocusOptions):
        raise TypeError(f"options must be an AutofocusOptions, got {type(options).__name__}")
    known = [f.name for f in dataclasses.fields(AutofocusOptions)]
    unknown = sorted(set(overrides) - set(known))
    if unknown:
        raise TypeError(f"autofocus() got unknown option(s) {', '.join(unknown)}; known: {', '.join(known)}")
    return dataclasses.replace(options, **overrides) if overrides else options


def resolve_target(recording: Recording, view, roi) -> tuple[int | None, Camera, tuple | None]:
    """(image index of the view or None, the view camera, the checked ROI) of an `autofocus` call.

    Raises:
        AutofocusError: fewer than 2 views, or an ROI that is not inside the view or smaller than 8 pixels.
    """
    if len(recording) < 2:
        raise AutofocusError(f"autofocus needs at least 2 views with distinct centres, the recording has "
                             f"{len(recording)}")
    view_index = view if isinstance(view, (int, np.integer)) else None
    cam_view = resolve_view(recording, view)
    if view_index is not None:
        view_index = recording._index(view_index)
    if roi is not None:
        roi = check_roi(roi, cam_view.intrinsics.width, cam_view.intrinsics.height, min_size=8, what="view")
    return view_index, cam_view, roi


def view_aux(view: Camera, roi, surface: str) -> dict:
    """The per-call constants of the surface parameterisations (`peeropt._autofocus.parameters`): the ROI
    centre ray "ray" (view frame, z = 1), the world-plane gain "g" (world z per metre along the view axis on
    that ray) and the view's camera z "cz".

    Raises:
        SurfaceError: "world-plane" with a view axis parallel to the world planes Z = const.
    """
    ray = centre_ray(view, roi)
    g = float((np.asarray(view.T_world_camera.rotation, np.float64) @ ray)[2])
    cz = float(np.asarray(view.T_world_camera.translation)[2])
    if surface == "world-plane" and abs(g) < 1e-3:
        raise SurfaceError("the view axis is parallel to the world plane Z = const: no world plane is in front")
    # Converted on the host (`_on_device`): a device conversion compiles a program of its own on the first call.
    return {"ray": _on_device(ray, np.float32), "g": _on_device(g, np.float32), "cz": _on_device(cz, np.float32)}


@dataclasses.dataclass
class Prepared:
    """What the stages after the first share: the sweep's planes (`SweepRange`), the aperture (m), the
    full-resolution focal length (px), the downsampling factor, the parameterisation constants (`view_aux`),
    the per-view noise and the evaluation (`ev`, made on first use: the layers search, which reads only the
    images it compares, never needs the whole downsampled recording)."""

    planes: SweepRange
    aperture: float
    focal_px: float
    downsample: int
    aux0: dict
    view_noise: float
    make_ev: object  # () -> Evaluation
    _ev: Evaluation | None = None

    @property
    def ev(self) -> Evaluation:
        if self._ev is None:
            self._ev = self.make_ev()
        return self._ev


def prepare(recording: Recording, view: Camera, view_index, roi, surface: str, options: AutofocusOptions) -> Prepared:
    """Stage 1: the evaluation view and everything the later stages share.

    Raises:
        AutofocusError: no baseline (every camera centre projects to one point in the view).
        SurfaceError: an empty sweep range, a world plane parallel to the view axis.
    """
    aperture, f_full = sweep_geometry(recording, view)
    if aperture <= 1e-9:
        raise AutofocusError("autofocus needs a baseline: all camera centres project to one point in the view")
    view_s, s = evaluation_scale(recording, view, roi, options.max_pixels, options.downsample)
    planes = sweep_range(options.near, options.far, focal_px=f_full / s, aperture=aperture,
                         view_width=view_s.intrinsics.width, step_px=options.step_px, max_sweep=options.max_sweep)
    aux0 = view_aux(view, roi, surface)
    aux0.update(dem_aux(surface, options.dem, aux0))  # kind "dem": the height field (parameters.dem_aux)
    noise = options.view_noise
    if noise is None:
        noise = downsampled_view_noise(recording, view_index, s)

    def make_ev() -> Evaluation:
        images, cameras, alpha, view_e, _ = evaluation_setup(recording, view, roi, options.max_pixels, s)
        return Evaluation(images=images, cameras=cameras, alpha=alpha, view=view_e,
                          view_noise=jnp.asarray(noise, jnp.float32),
                          min_coverage=jnp.asarray(options.min_coverage, jnp.float32),
                          measure=options.measure_for(surface))

    return Prepared(planes=planes, aperture=aperture, focal_px=f_full, downsample=s, aux0=aux0,
                    view_noise=float(noise), make_ev=make_ev)


def refine(ev: Evaluation, surface: str, planes, swept, aux0: dict, options: AutofocusOptions, focal_px: float):
    """Stages 3-4: the K peak starts of the sweep, refined (and, for a cylinder, refitted on the detrended
    score); returns the `Refinement` and the parameterisation constants it used."""
    starts = peak_starts(swept.scores, options.peaks)
    index = np.array([p[0] for p in starts])
    aux = refine_aux(aux0, planes.u, index, view_width=ev.view.intrinsics.width, focal_px=focal_px,
                     radius=options.radius, max_tilt_deg=options.max_tilt_deg)
    delta = options.detrend_px * planes.du_px if surface in PLANE_KINDS else 0.0
    fit = refine_peaks(ev, surface, planes.u, swept.scores, starts, aux, delta=delta, max_steps=options.max_steps,
                       tol=options.tol, relative=options.relative)
    shape_delta = options.detrend_px * planes.du_px if surface == "cylinder" and options.shape_detrend else 0.0
    if shape_delta > 0:
        fit = refit_cylinder(ev, fit, aux, delta=shape_delta, max_steps=options.max_steps, tol=options.tol)
    return fit, aux


def choose(peaks: list[Peak], planes, options: AutofocusOptions) -> tuple[int, str]:
    """Stage 5: the index of the chosen peak by `options.rule` and the reason, in words."""
    dists = np.array([p.distance for p in peaks])
    scores = np.array([p.score if np.isfinite(p.score) else -np.inf for p in peaks])
    chosen, reason = choose_peak(dists, scores, options.rule, options.ratio)
    if options.relative:
        reason += (f"; scores relative to the plain score (the detrended score {options.detrend_px:g} px divided by "
                   "the plain one)")
    if planes.capped:
        reason += (f"; the sweep was capped at {planes.max_sweep} planes ({(planes.step_u / planes.du_px):.2f} px per "
                   "step)")
    return chosen, reason


def without_fixed_content(recording: Recording, static_mask, detect: bool) -> tuple[Recording, float]:
    """The recording with the `static_mask` (H, W alpha, or None) and, when `detect`, the image-fixed content
    (`image_fixed_mask`) dropped from every image; also the fraction of pixels found image-fixed."""
    if static_mask is not None:
        recording = recording.with_static_mask(static_mask)
    if not detect or len(recording) < 3:
        return recording, 0.0
    fixed = image_fixed_mask(recording.images)
    fraction = float(fixed.mean())
    if fraction == 0.0 or fraction > 0.5:  # more than half the image not moving: no motion to tell content from
        return recording, 0.0 if fraction == 0.0 else fraction
    return recording.with_static_mask(~fixed, what="image-fixed content"), fraction


def autofocus(recording: Recording, view: Camera | int | None = None, *, surface: str = "plane", roi=None,
              static_mask=None, options: AutofocusOptions | None = None, **kwargs) -> AutofocusResult:
    """Find the focal surface that makes the view sharpest (see the module docstring for the method).

    Args:
        recording: the posed images (at least 2, with distinct camera centres).
        view: the virtual camera: None (the middle image's camera), an image index or a Camera.
        surface: "plane" (fronto-parallel), "tilted-plane", "world-plane" (Z = z, e.g. airborne ground),
            "cylinder" or "half-sphere".
        roi: optional (x, y, w, h) in view pixels (x = column, at least 8 x 8) scored instead of the whole view.
        static_mask: optional (H, W) alpha (1 keep, 0 drop) applied to every image before scoring (a lens
            mount, a stamp at a known place; `peeropt autofocus --mask FILE`). With `fixed_content=True`
            image-fixed content is also found and dropped (`peeropt autofocus --fixed-content`).
        options: how to search (`AutofocusOptions`; default its defaults).
        **kwargs: any field of `AutofocusOptions` (measure, near, far, peaks, rule, ratio, step_px, max_sweep,
            max_pixels, downsample, min_coverage, view_noise, batch, max_tilt_deg, radius, max_steps, tol,
            detrend_px, relative, shape_detrend, polish, polish_pixels, polish_px, progress), replacing the
            one of `options`: `autofocus(rec, near=1.0)` is `autofocus(rec, options=AutofocusOptions(near=1.0))`.

    Returns:
        AutofocusResult.

    Raises:
        AutofocusError (a ValueError): a bad option value (named), an unknown kind, an option that does not
            suit the kind, an ROI outside the view, too few views or no baseline.
        SurfaceError: a sweep range behind the camera (near <= 0 or far <= near), a view parallel to the world
            plane ("world-plane").
        TypeError: an unknown keyword.
    """
    t_start = time.perf_counter()
    opts = resolve_options(options, kwargs)
    opts.check_for(surface)
    view_index, cam_view, roi = resolve_target(recording, view, roi)
    recording, fixed_fraction = without_fixed_content(recording, static_mask, opts.fixed_content)
    prep = prepare(recording, cam_view, view_index, roi, surface, opts)
    lay_info = None
    if opts.search in ("combined", "layers") and surface in LAYER_KINDS:
        lay_info = find_target_layer(recording, prep, cam_view, view_index, roi, surface, opts)
        if lay_info["layers"]:
            by_layers = _layer_result(recording, cam_view, view_index, roi, surface, opts, prep, lay_info, t_start,
                                      fixed_fraction)
            if opts.search == "layers":
                return _with_warnings(by_layers)
            t_sharp = time.perf_counter()  # the preparation is shared, counted in the layers result's timings
            by_sharpness = _sharpness_result(recording, cam_view, view_index, roi, surface, opts, prep, t_sharp,
                                             t_sharp, fixed_fraction, None)
            return _with_warnings(combine(by_layers, by_sharpness, prep.focal_px * prep.aperture, fixed_fraction))
    # The sharpness search: alone, or where the layers search found no layer (`lay_info` then says so).
    return _with_warnings(_sharpness_result(recording, cam_view, view_index, roi, surface, opts, prep, t_start,
                                            time.perf_counter(), fixed_fraction, lay_info),
                          fallback=lay_info is not None)


# A result is flagged (`AutofocusResult.warnings`) when its chosen consistency layer is less significant than
# this (robust sd above the median vote). Why: on the independent evaluation sets (docs/autofocus_eval.md, the
# default search at 0dfcf0e) such choices were right in 2 of 7 tuning and 3 of 5 held-out scenes, against 73 of
# 90 and 72 of 91 unflagged results; the threshold was read off the tuning set.
WEAK_LAYER_SD = 5.0


def result_warnings(result: AutofocusResult, *, fallback: bool = False) -> tuple[str, ...]:
    """What makes `result` doubtful, in words: `fallback` (the layers search found no layer, so the sharpness
    search's choice was taken), a chosen consistency layer below `WEAK_LAYER_SD`, a chosen peak at an end of the
    sweep, or the plain score highest at its far end (the surface may lie outside the searched range; the plain
    score's maximum at the near end is not flagged, as plain sharpness rises towards the cameras on real data,
    where fewer views overlap)."""
    out = []
    if fallback:
        out.append("no consistency layer stood out, so the sharpness search's peak was taken: on the independent "
                   "evaluation sets that fallback was right in none of 7 scenes; give occluder masks or the range "
                   "(near / far) by hand, and read the sweep before trusting this distance")
    taken = [lay for lay in result.layers if lay.role == "target"]
    if taken and taken[0].significance < WEAK_LAYER_SD:
        out.append(f"the chosen layer is weak ({taken[0].significance:.1f} robust sd above the median vote, below "
                   f"{WEAK_LAYER_SD:g}): on the independent evaluation sets such choices were right in 5 of 12 "
                   "scenes, against 4 in 5 above it")
    last = len(result.sweep_distances) - 1
    ends = set()
    if result.peaks and last > 0:
        ends |= {int(result.peaks[result.chosen_peak].index)} & {0, last}
    plain = None if result.sweep_plain_scores is None else np.asarray(result.sweep_plain_scores, np.float64)
    if plain is not None and last > 0 and np.isfinite(plain).any() and int(np.nanargmax(plain)) == last:
        ends.add(last)  # the plain score's maximum lies beyond the far end (near the cameras it rises anyway)
    for index in sorted(ends):
        end, what = ("near", "nearer than") if index == 0 else ("far", "farther than")
        out.append(f"the sweep's {end} end ({float(result.sweep_distances[index]):.4g} m) holds the chosen peak or "
                   f"the highest plain score: the surface may lie {what} the searched range; widen it (near / far) "
                   "to check")
    return tuple(out)


def _with_warnings(result: AutofocusResult, *, fallback: bool = False) -> AutofocusResult:
    return dataclasses.replace(result, warnings=result_warnings(result, fallback=fallback))


def _sharpness_result(recording: Recording, cam_view: Camera, view_index, roi, surface: str, opts: AutofocusOptions,
                      prep: Prepared, t_start: float, t_prepared: float, fixed_fraction: float,
                      lay_info: dict | None) -> AutofocusResult:
    """Stages 2-6, the sharpness search, on the prepared evaluation; `lay_info`: a layers search that found no
    layer (its cost and the reason are added), or None."""
    ev, planes, s = prep.ev, prep.planes, prep.downsample
    delta = opts.detrend_px * planes.du_px if surface in PLANE_KINDS else 0.0
    swept = sweep(ev, planes, prep.aux0, kind="world-plane" if surface == "world-plane" else "plane", delta=delta,
                  batch=opts.batch, relative=opts.relative, progress=opts.progress)
    t_swept = time.perf_counter()
    fit, aux = refine(ev, surface, planes, swept, prep.aux0, opts, prep.focal_px / s)
    t_refined = time.perf_counter()
    peaks, sources = build_peaks(surface, planes.u, swept.scores, fit, aux, cam_view)
    chosen, reason = choose(peaks, planes, opts)
    if lay_info is not None:
        reason = "no consistency layer stood out (the layers search), so the sharpness search chose: " + reason
    best, j = peaks[chosen], sources[chosen]
    polished = polish_peak(recording, cam_view, view_index, roi, ev.view, fit.ys[j], fit.brackets[j], aux,
                           kind=surface, measure=ev.measure, options=opts, detrended=fit.detrended,
                           focal_px=prep.focal_px, aperture=prep.aperture, step_u=planes.step_u,
                           distance_before=best.distance)
    t_end = time.perf_counter()
    timings = {"prepare": t_prepared - t_start, "sweep": t_swept - t_prepared, "refine": t_refined - t_swept,
               "polish": t_end - t_refined, "total": t_end - t_start}
    if lay_info is not None:
        timings["layers"] = lay_info["seconds"]
    final = best if polished is None else polished
    return AutofocusResult(
        surface=final.surface, kind=surface, distance=final.distance, score=final.score,
        sweep_distances=1.0 / planes.u, sweep_scores=swept.scores, peaks=tuple(peaks), chosen_peak=chosen,
        rule=opts.rule, ratio=opts.ratio, reason=reason,
        evaluations=swept.evaluations + fit.evaluations + (0 if polished is None else polished.evaluations)
        + (0 if lay_info is None else lay_info["sweep"].evaluations),
        timings=timings, downsample=s, aperture=prep.aperture, focal_px=prep.focal_px / s,
        step_inverse_distance=planes.step_u, view_noise=prep.view_noise, sweep_plain_scores=swept.plain,
        detrend_px=opts.detrend_px if delta > 0 else 0.0, measure=ev.measure,
        polish=None if polished is None else polished.info, relative=opts.relative,
        fixed_fraction=fixed_fraction, search=opts.search)


def combine(by_layers: AutofocusResult, by_sharpness: AutofocusResult, f_a: float,
            fixed_fraction: float) -> AutofocusResult:
    """The "combined" search's result: the farther of the layers search's and the sharpness search's results
    (a sharpness result with less than `layers.INFINITY_PX` of disparity, f_a / distance, is not taken).

    Why: both searches err mostly by returning an occluder nearer than the target (the sharpness search in
    three scenes of four on the independent set; the layers search where occluders are so dense that too few
    views see the target, e.g. 7 of the 50 procedural foliage scenes, whose target the sharpness search found).
    On the first 40 scenes of the independent tuning set the farther of the two was right as often as the
    layers search alone (18) and on the 50 foliage scenes as often as the sharpness search (48).
    """
    d_sharp = float(by_sharpness.distance)
    sharp_ok = math.isfinite(d_sharp) and d_sharp > 0 and f_a / d_sharp >= INFINITY_PX
    evaluations = by_layers.evaluations + by_sharpness.evaluations
    timings = {"layers": by_layers.timings.get("layers", 0.0), "sharpness": by_sharpness.timings["total"],
               "total": by_layers.timings["total"] + by_sharpness.timings["total"]}
    if sharp_ok and d_sharp > by_layers.distance:
        layers = tuple(dataclasses.replace(lay, role="occluder" if lay.distance < d_sharp else "beyond")
                       for lay in by_layers.layers)
        reason = (f"the sharpness search's choice ({d_sharp:.3f} m) is farther than the consistency layers' target "
                  f"({by_layers.distance:.3f} m), so the layers are taken for occluders in front of it; the "
                  f"sharpness search: {by_sharpness.reason}")
        return dataclasses.replace(by_sharpness, search="combined", layers=layers, reason=reason,
                                   evaluations=evaluations, timings=timings, fixed_fraction=fixed_fraction)
    why = ("at infinity" if not sharp_ok else "nearer, taken for an occluder")
    reason = (f"{by_layers.reason}; the sharpness search's choice ({d_sharp:.3f} m) is {why}")
    return dataclasses.replace(by_layers, search="combined", reason=reason, evaluations=evaluations,
                               timings=timings)


# The split-aperture agreement (`peeropt._autofocus.split`, `AutofocusOptions.split`): its layer overrides the
# consistency choice only when at least this significant (robust sd above the median vote). Why: a second detector
# doubles the chances of a false layer beyond the target; on the 100 tuning scenes the split layers that overrode
# wrongly had 4.1-5.6 sd (5 of 7), the right ones 5.9-30.6 sd (8 of 8): 5 sd took the tuning scenes from 80 to 82
# (docs/autofocus_eval.md).
SPLIT_MIN_SIGNIFICANCE = 5.0
# Plane steps of the layers search: at most this many (a longer sweep gets a coarser step).
LAYER_MAX_SWEEP = 384
# Pixels of the layers polish's centred crop at least (a 128 x 128 crop of the 300 x 1080^2 demo recording
# held too little of the target: 1.41 px off, against 0.09 px with 256 x 256).
LAYER_POLISH_PIXELS = 256 * 256


def find_target_layer(recording: Recording, prep: Prepared, view: Camera, view_index, roi, surface: str,
                      options: AutofocusOptions) -> dict:
    """The layers search (`peeropt._autofocus.layers`) on the images it compares (`layers.sweep_views`) downsampled
    to at most max(`LAYER_SOURCE_PIXELS`, `max_pixels`) pixels, from a strided grid of at most max(`LAYER_PIXELS`,
    `max_pixels`) of the view's pixels: {"sweep": LayerSweep, "layers": the layers with their roles, "chosen": index
    of the chosen one (None when none), "reason", "planes": the SweepRange, "downsample", "seconds"}."""
    t0 = time.perf_counter()
    n_view = max(LAYER_PIXELS, options.max_pixels)
    # Only the images the sweep compares are downsampled (300 images of 1080 x 1080 at 360 x 360 would hold
    # 0.47 GB of float32 for 31 of them used).
    use = sweep_views(len(recording), view_index)
    sub = recording if len(use) == len(recording) else recording.subset(use)
    sub_index = None if view_index is None else int(np.flatnonzero(use == int(view_index))[0])
    images, cameras, alpha, view_src, s = evaluation_setup(sub, view, roi, max(LAYER_SOURCE_PIXELS, n_view),
                                                           options.downsample, host=True)
    vi = view_src.intrinsics
    stride = max(1, math.ceil(math.sqrt(vi.width * vi.height / n_view)))
    view_s = strided_view(view_src, stride)
    planes = sweep_range(options.near, options.far, focal_px=prep.focal_px / s, aperture=prep.aperture,
                         view_width=vi.width, step_px=STEP_PX, max_sweep=LAYER_MAX_SWEEP)
    kind = "world-plane" if surface == "world-plane" else "plane"
    ls = layer_sweep(images, alpha, cameras, view_s, sub_index, planes.u, prep.aux0, kind=kind,
                     du_px=planes.du_px, full_du_px=1.0 / (prep.focal_px * prep.aperture),
                     progress=options.progress)
    split = None
    if options.rule == "farthest" and options.split:
        split = split_sweep(sub, cropped_view(view, roi), sub_index, planes.u, prep.aux0, kind=kind,
                            du_px=planes.du_px, full_du_px=1.0 / (prep.focal_px * prep.aperture),
                            progress=options.progress)
        ls = dataclasses.replace(ls, evaluations=ls.evaluations + split.evaluations)
    found = ls.layers
    chosen, reason = choose_layer(found, options.rule) if found else (None, "")
    offset = 0.0
    if split is not None:
        found, chosen, reason, offset = _with_split(found, chosen, reason, split)
    if chosen is None:
        return {"sweep": ls, "layers": (), "chosen": None, "reason": "", "planes": planes, "downsample": s,
                "stride": stride, "seconds": time.perf_counter() - t0}
    if planes.capped:
        reason += f"; the layer sweep was capped at {planes.max_sweep} planes"
    return {"sweep": ls, "layers": with_roles(found, chosen), "chosen": chosen, "reason": reason,
            "planes": planes, "downsample": s, "stride": stride, "seconds": time.perf_counter() - t0,
            "offset": offset}


def _with_split(found: tuple, chosen, reason: str, split) -> tuple[tuple, int | None, str, float]:
    """(the consistency layers and the split-aperture ones, nearest first; the chosen index among them; the
    reason; the chosen layer's sub-plane offset in planes): the farther of the consistency choice and the
    farthest split-aperture layer with at least `INFINITY_PX` of disparity and `SPLIT_MIN_SIGNIFICANCE`, when it
    lies more than `SURFACE_PX` beyond it (else the consistency choice stands)."""
    extra = tuple(dataclasses.replace(lay, method="split") for lay in split.layers)
    merged = tuple(sorted(found + extra, key=lambda lay: -lay.disparity_px))
    finite = [lay for lay in extra
              if lay.disparity_px >= INFINITY_PX and lay.significance >= SPLIT_MIN_SIGNIFICANCE]
    base = None if chosen is None else found[chosen]
    pick, offset = base, 0.0
    if finite and (base is None or finite[-1].disparity_px < base.disparity_px - SURFACE_PX):
        pick = finite[-1]
        offset = peak_offset(split.votes, pick.index)
        why = (f"the split-aperture agreement's farthest of {len(finite)} layer(s): {pick.distance:.3f} m "
               f"({pick.disparity_px:.2f} px of disparity, {pick.significance:.1f} robust sd above the median vote)")
        reason = why + ("; no consistency layer" if base is None else
                        f", beyond the consistency layers' choice at {base.distance:.3f} m (taken for an occluder; "
                        f"{reason})")
    elif extra:
        reason += f"; the split-aperture agreement found {len(extra)} layer(s), none farther"
    if pick is None:
        return merged, None, reason, 0.0
    return merged, merged.index(pick), reason, offset


def _plane_of(kind: str, u: float, aux: dict):
    return _sweep_plane(kind, jnp.float32(u), aux)


_sweep_plane = jax.jit(sweep_plane, static_argnums=0)  # one program, not each of the plane's eager operations


def _layer_result(recording: Recording, view: Camera, view_index, roi, surface: str, opts: AutofocusOptions,
                  prep: Prepared, lay: dict, t_start: float, fixed_fraction: float) -> AutofocusResult:
    """The result of the layers search for a plane kind: the chosen layer located at full resolution by the
    same vote (`layers.polish_layer`) on a centred crop of at most max(`polish_pixels`, `LAYER_POLISH_PIXELS`)
    pixels."""
    ls, layers, chosen = lay["sweep"], lay["layers"], lay["chosen"]
    kind = "world-plane" if surface == "world-plane" else "plane"
    aux = prep.aux0
    i0 = layers[chosen].index
    by_split = layers[chosen].method == "split"
    u0 = float(ls.u[i0])
    if by_split and lay.get("offset") and 0 <= i0 + 1 < len(ls.u):
        u0 += float(lay["offset"]) * float(ls.u[i0 + 1] - ls.u[i0])
    planes = [_plane_of(kind, ls.u[lay_.index], aux) for lay_ in layers]
    peaks = [Peak(index=lay_.index, sweep_distance=float(1.0 / ls.u[lay_.index]), sweep_score=lay_.vote,
                  prominence=lay_.significance, distance=view_distance(plane, view, aux["ray"]), score=lay_.vote,
                  surface=plane, converged=True, steps=0) for lay_, plane in zip(layers, planes)]
    t_swept = time.perf_counter()
    u, score, polish, evaluations = u0, layers[chosen].vote, None, ls.evaluations
    full_du = 1.0 / (prep.focal_px * prep.aperture)
    # The polish is the consistency vote's: a layer found by the split-aperture agreement keeps its sub-plane
    # peak (the consistency vote has no dip there, which is why the split detector found it).
    if opts.polish and not by_split and (lay["downsample"] > 1 or lay["stride"] > 1):
        p_images, p_cams, p_alpha, p_view, crop = polish_setup(recording, view, roi,
                                                               max(opts.polish_pixels, LAYER_POLISH_PIXELS),
                                                               host=True)
        half = max(float(opts.polish_px), 0.5 * lay["downsample"])
        u, p_score, n_planes = polish_layer(p_images, p_alpha, p_cams, p_view, view_index, u0, aux, kind=kind,
                                            full_du_px=full_du, half_px=half)
        if np.isfinite(p_score):
            score = p_score
        evaluations += n_planes
        polish = {"shift_px": (u - u0) / full_du, "window_px": half, "crop": list(crop), "steps": n_planes,
                  "score": float(p_score), "distance_before": peaks[chosen].distance}
    final = _plane_of(kind, u, aux)
    t_end = time.perf_counter()
    timings = {"prepare": t_swept - t_start - lay["seconds"], "layers": lay["seconds"], "sweep": lay["seconds"],
               "refine": 0.0, "polish": t_end - t_swept, "total": t_end - t_start}
    return AutofocusResult(
        surface=final, kind=surface, distance=view_distance(final, view, aux["ray"]), score=float(score),
        sweep_distances=1.0 / ls.u, sweep_scores=ls.votes, peaks=tuple(peaks), chosen_peak=chosen, rule=opts.rule,
        ratio=opts.ratio, reason=lay["reason"], evaluations=int(evaluations), timings=timings,
        downsample=lay["downsample"], aperture=prep.aperture, focal_px=prep.focal_px / lay["downsample"],
        step_inverse_distance=lay["planes"].step_u, view_noise=prep.view_noise, sweep_plain_scores=None,
        detrend_px=0.0, measure="consistency", polish=polish, relative=False, fixed_fraction=fixed_fraction,
        search="layers", layers=layers)
