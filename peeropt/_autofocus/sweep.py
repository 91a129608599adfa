"""The coarse sweep: fronto-parallel planes (or world planes Z = z) uniform in inverse distance, scored in
batches of one shape (module docstring of `peeropt._autofocus.search`, step 2)."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._geometry.surfaces import Plane
from .evaluation import Evaluation
from .options import check_sweep_range
from .scoring import score

__all__ = ["SweepRange", "Sweep", "sweep_range", "sweep_plane", "extend_sweep", "score_planes", "detrend_sweep",
           "sweep"]


@dataclasses.dataclass(frozen=True)
class SweepRange:
    """The sweep's planes.

    Attributes:
        u: (K,) inverse distances of the planes (1 / m along the view axis at the ROI centre), near to far.
        step_u: the step between planes (1 / m).
        du_px: the inverse distance of one pixel of disparity across the aperture at the evaluation resolution.
        capped: whether `max_sweep` made the step coarser than asked.
        max_sweep: the cap.
    """

    u: np.ndarray
    step_u: float
    du_px: float
    capped: bool
    max_sweep: int

    @property
    def near(self) -> float:
        return float(1.0 / self.u[0])

    @property
    def far(self) -> float:
        return float(1.0 / self.u[-1])


@dataclasses.dataclass(frozen=True)
class Sweep:
    """The scored sweep: `u` (K,) near to far, `plain` (K,) the plain measure (-inf where not finite),
    `scores` (K,) the score the peaks are found on (detrended, relative or plain; -inf where not finite), and
    `evaluations` the integrals computed (batch padding included)."""

    u: np.ndarray
    plain: np.ndarray
    scores: np.ndarray
    evaluations: int


def sweep_range(near, far, *, focal_px: float, aperture: float, view_width: int, step_px: float,
                max_sweep: int) -> SweepRange:
    """The planes between `near` and `far` (m; None: the defaults below), `step_px` pixels of disparity apart.

    Defaults: near is where the disparity across the aperture is half the view's width (the extreme views then
    overlap on half the view; at least 4 steps), far where it is one step. At least 3 planes, at most
    `max_sweep` (then the step is coarser). `focal_px` and `view_width` are those of the evaluation view.

    Raises:
        SurfaceError: near <= 0 or far <= near.
    """
    du_px = 1.0 / (focal_px * aperture)  # inverse distance of one pixel of disparity across the aperture
    if near is None:
        near = focal_px * aperture / max(4.0 * step_px, view_width / 2.0)
    if far is None:
        far = focal_px * aperture / step_px
    near, far = float(near), float(far)
    check_sweep_range(near, far)
    u_near, u_far = 1.0 / near, 1.0 / far
    n_steps = int(math.floor((u_near - u_far) / (step_px * du_px))) + 1
    n_steps = min(max(n_steps, 3), int(max_sweep))
    u = np.linspace(u_near, u_far, n_steps)  # near to far
    capped = n_steps == int(max_sweep) and (u_near - u_far) / (step_px * du_px) + 1 > max_sweep
    return SweepRange(u=u, step_u=float(abs(u[1] - u[0])), du_px=du_px, capped=bool(capped),
                      max_sweep=int(max_sweep))


def extend_sweep(u: np.ndarray, step_u: float, delta: float) -> tuple[np.ndarray, int]:
    """The sweep extended by `delta` (1 / m) on both sides, at the sweep's step (on the far side only while the
    plane stays in front of the camera): (u_all near to far, the number of planes added on the near side)."""
    n_ext = int(math.ceil(delta / step_u - 1e-6)) if delta > 0 else 0
    u_near_ext = u[0] + step_u * np.arange(n_ext, 0, -1)
    u_far_ext = u[-1] - step_u * np.arange(1, n_ext + 1)
    u_far_ext = u_far_ext[u_far_ext > 0.01 * step_u]
    return np.concatenate([u_near_ext, u, u_far_ext]), len(u_near_ext)


def sweep_plane(kind: str, u, aux: dict) -> Plane:
    """The sweep plane at inverse distance `u` (1 / m along the view axis at the ROI centre; an array gives a
    batch): "plane" the fronto-parallel plane at 1 / u, "world-plane" the world plane Z = cz + g / u."""
    if kind == "world-plane":
        return Plane.world_z(aux["cz"] + aux["g"] / u)
    return Plane.at_distance(1.0 / u)


@functools.partial(jax.jit, static_argnames=("kind", "measure"))
def _sweep_scores(images, cameras, view, alpha, inv_distances, aux, view_noise, min_coverage, *, kind, measure):
    """Scores (B,) of the sweep planes at inverse distances (B,)."""
    surfaces = jax.vmap(lambda u: sweep_plane(kind, u, aux))(inv_distances)
    return score(images, cameras, view, alpha, surfaces, view_noise, min_coverage, measure=measure)


def score_planes(ev: Evaluation, u_all: np.ndarray, aux, *, kind: str, batch: int, progress: bool = False,
                 desc: str | None = None) -> tuple[np.ndarray, int]:
    """Plain scores (n,) (NaN where not finite) of the planes at inverse distances `u_all` (n,), in focal
    stacks of `batch` planes (the last one padded: one compilation), and the integrals computed.

    `kind`: "plane" (fronto-parallel planes at distance 1 / u) or "world-plane" (Z = cz + g / u). `progress`
    shows a progress bar labelled `desc`.
    """
    n_all = len(u_all)
    n_batches = math.ceil(n_all / batch)
    padded = np.concatenate([u_all, np.full(n_batches * batch - n_all, u_all[-1])]).astype(np.float32)
    chunks = range(n_batches)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc=desc or f"sweep {n_all} planes", unit="batch")
    scores = []
    for b in chunks:
        sc = _sweep_scores(*ev.arrays, jnp.asarray(padded[b * batch:(b + 1) * batch]), aux, ev.view_noise,
                           ev.min_coverage, kind=kind, measure=ev.measure)
        scores.append(np.asarray(sc))
    all_scores = np.concatenate(scores)[:n_all].astype(np.float64)
    return np.where(np.isfinite(all_scores), all_scores, np.nan), n_batches * batch


def detrend_sweep(u: np.ndarray, u_all: np.ndarray, all_scores: np.ndarray, n_near: int, delta: float,
                  relative: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(plain (K,), score (K,)) of the sweep planes `u` from the scores of the extended sweep `u_all`, whose
    first `n_near` planes lie nearer than `u`. The score is the detrended one with offset `delta` (1 / m; the
    plain one when 0), divided by the plain one when `relative` (-inf where the plain one is <= 0)."""
    plain = all_scores[n_near:n_near + len(u)]
    if delta <= 0:
        return plain, plain
    # The scores at u +- delta, linear in u between sweep planes (exact when delta is a whole number of
    # steps); past the far end of the extended sweep only the near side exists.
    asc_u, asc_s = u_all[::-1], all_scores[::-1]
    s_near = np.interp(u + delta, asc_u, asc_s)
    s_far = np.interp(u - delta, asc_u, asc_s)
    scores = np.where(u - delta >= asc_u[0] - 1e-12 * abs(asc_u[0]), plain - 0.5 * (s_near + s_far),
                      plain - s_near)
    if relative:
        with np.errstate(divide="ignore", invalid="ignore"):
            scores = np.where(plain > 0, scores / plain, -np.inf)
    return plain, scores


def sweep(ev: Evaluation, planes: SweepRange, aux, *, kind: str, delta: float, batch: int, relative: bool = False,
          progress: bool = False) -> Sweep:
    """Score the sweep's planes: the extended sweep (by `delta`, 1 / m) in batches, then the detrended score."""
    u_all, n_near = extend_sweep(planes.u, planes.step_u, delta)
    all_scores, evaluations = score_planes(ev, u_all, aux, kind=kind, batch=batch, progress=progress,
                                           desc=f"sweep {len(planes.u)} planes")
    plain, scores = detrend_sweep(planes.u, u_all, all_scores, n_near, delta, relative)
    return Sweep(u=planes.u, plain=np.where(np.isfinite(plain), plain, -np.inf),
                 scores=np.where(np.isfinite(scores), scores, -np.inf), evaluations=evaluations)
