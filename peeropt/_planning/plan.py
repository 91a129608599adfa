"""Peering plans: N camera poses inside a robot's reach, ordered into a path, maximising visibility.

Method:
  1. candidates: a dense grid of poses in a 3-parameter family q = (x, y, pan) that contains the three
     reference motions (horizontal and diagonal shifts: pan = 0; axial rotation: x = y = 0), each checked for
     reach (inverse kinematics of the robot, or a polygon; for a robot the grid is refitted to the feasible
     cells' extent), plus the reference motions' own poses, so that the starting pattern is one of the choices;
  2. greedy next-best-view over the candidates on exact visibility (line of sight through the scene's
     occluders, or an occluder layer estimated from a first scan's masks), then (coverage) an exchange pass:
     each chosen view in turn replaced by the candidate that raises the exact objective most; both keep the
     camera centres a minimum separation apart where the reach has room (closer views see the occluders
     nearly alike);
  3. continuous refinement of the N poses with optimistix (BFGS) through the smooth surrogate (blurred
     occupancy), with reach as a penalty on a signed-distance field of the feasible grid, then projection:
     a refined pose that leaves the reach falls back to its greedy pose;
  4. keep the best of (refined, greedy, starting pattern) on the exact objective: never worse than the start;
  5. path ordering (nearest neighbour + 2-opt on the time between poses under the speed / acceleration
     limits), sample times of a stop-at-each-pose path, and the robot's joint trajectory (`check_motion`).

Objectives (a point's visibility: its seeing views over the views that frame it, as in an integral): "coverage"
(with occlusion masking: the fraction of target points seen by at least one view, with a floor on the mean
visibility, by default the starting pattern's, below which coverage is traded for visibility; ties broken by
the masked integral's noise, the mean of 1 / count) and "contrast" (without masking: mean visibility minus
`spread_weight` times its standard deviation over the target).

Convention: poses `T_start_camera` relative to the centre (nominal) camera, OpenCV axes, metres, radians.
The family: `T_start_camera(q) = P(pan) @ S(x, y)`, with P the axial-rotation pose about a pivot `pivot`
m behind the camera (`peeropt._geometry.motions.axial_rotation`) and S a shift in the turned camera's x-y plane.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Real

from .._geometry.cameras import Pose, pinhole_from_fov
from .._geometry.motions import Motion
from .._robot.model import rest_to_rest_time
from .._robot.reach import (
    REFERENCE_MOTIONS,
    PlanarReach,
    PlanError,
    ReachModel,
    poses_from_params,
    reach_model,
)
from .._robot.reach import sd_at as _sd_at
from .visibility import (
    OccupancyField,
    in_frustum,
    occupancy_field,
    soft_visibility,
    target_points,
    visibility_matrix,
)

__all__ = [
    "Plan",
    "PlanError",
    "PlanOptions",
    "PlanarReach",
    "ReachModel",
    "reach_model",
    "poses_from_params",
    "greedy_selection",
    "exchange_improve",
    "order_path",
    "plan",
    "write_plan",
    "load_plan",
    "estimate_occluder_distance",
    "REFERENCE_MOTIONS",
    "OBJECTIVES",
    "VisibilityTask",
    "References",
    "Candidates",
    "Selection",
    "visibility_task",
    "reference_stage",
    "candidate_stage",
    "selection_inputs",
    "initial_pattern",
    "exchange_pass",
    "refinement",
    "keep_best",
    "path_timing",
    "robot_check",
]

OBJECTIVES = ("coverage", "contrast")
COUNT_DECAY = 0.3  # coverage: a point's k-th view is worth 0.3^(k-1) of its first (k <= 3)
VIS_TIEBREAK = 1e-3  # greedy coverage: weight of a candidate's visibility (breaks ties only)
# Coverage objective = seen fraction + 0.05 * the mean fraction of all views seeing a point (visible samples per
# view; a view not framing the point counts as not seeing it): a point of coverage outweighs 0.2 of it, so
# coverage comes first and the visible samples decide among equally covering plans. The samples, not the mean
# visibility over framing views, are the tie-break: the latter rewards turned views that frame only part of the
# target (and leave the integral there with fewer samples); it is bounded below by the floor instead.
MEAN_WEIGHT = 0.05
# The coverage objective's floor on mean visibility (`PlanOptions.mean_floor`): each unit of mean visibility below
# the floor costs 10 of seen fraction, so the exchange trades coverage for visibility until the floor is met.
MEAN_FLOOR_PENALTY = 10.0
# The exchange aims this far above the floor, so that a plan meeting it has a measurably higher mean visibility
# than the pattern that set it (about one view in 30 seeing 6 % more of the target).
MEAN_FLOOR_MARGIN = 0.002
# Views closer than the minimum separation see the occluders nearly alike (a small shift moves an occluder's
# image by less than its size); a candidate that close to a selected view costs this much, so that it is taken
# only where every other candidate is as close.
SEPARATION_PENALTY = 0.01
# Default minimum separation of the camera centres: 0.7 * sqrt(area / N) for N views over the reach's area of
# camera centres (a hexagonal packing of N views is 1.07 * sqrt(area / N) apart; 0.7 leaves room to choose).
SEPARATION_FACTOR = 0.7
CANDIDATE_BLOCK = 256  # candidate matrices are padded to a multiple of this: one compilation serves many reaches


# ------------------------------------------------------------------------------------------ options


def _is_number(x) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool) and math.isfinite(x)


def _is_count(x, least: int) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool) and x >= least


def _bad(name: str, value, allowed: str) -> PlanError:
    return PlanError(f"PlanOptions.{name} must be {allowed}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class PlanOptions:
    """How `plan` plans (every field checked when made; a bad value raises PlanError naming it).

    Attributes:
        samples: N poses to plan (an integer >= 1).
        duration: seconds the path may take (> 0; default None: its minimum under the limits); shorter than the
            minimum raises PlanError.
        objective: "coverage" (with masking) or "contrast" (without; mean - spread_weight * std).
        spread_weight: the contrast objective's weight of the visibility's standard deviation (>= 0).
        grid: (width, height) of the target point grid (integers >= 1).
        width: image width (px, integer >= 2) of the scene's camera at which the occluders are baked.
        focal_distance: the target depth (m, > 0; default: the scene's target distance; required for recordings).
        occluder_distance: recordings: depth (m, > 0) of the occluder layer (default: estimated from the masks).
        refine: run the continuous refinement; refine_steps: its BFGS steps (integer >= 1).
        blur: surrogate blur (m at 1 m, > 0).
        crop: the target points cover this central fraction (0, 1] of the centre view (see `target_points`).
        mean_floor: coverage objective: the mean visibility the plan must not fall below; each unit short of it
            costs MEAN_FLOOR_PENALTY of seen fraction, so the exchange stage gives up some coverage to meet it
            (it aims MEAN_FLOOR_MARGIN above). "start" (default): the starting pattern's (the reference motion
            with the highest seen fraction, then mean visibility), so that the plan improves on it in both
            where the reach allows; "references": the highest of the three reference motions'; a number in
            [0, 1]; None: no floor (coverage first). Ignored by "contrast".
        min_separation: metres between the planned camera centres (the combinatorial stages take a candidate
            closer than this to a chosen view only where no other is left): "auto" (default) SEPARATION_FACTOR *
            sqrt(area / samples) over the area of the reachable camera centres; a number >= 0; None or 0: none.
            Coverage objective only (contrast plans choose their views by the spread they leave).
        progress: a progress bar over the stages.
    """

    samples: int = 30
    duration: float | None = None
    objective: str = "coverage"
    spread_weight: float = 1.0
    grid: tuple[int, int] = (64, 48)
    width: int = 160
    focal_distance: float | None = None
    occluder_distance: float | None = None
    refine: bool = True
    refine_steps: int = 40
    blur: float = 0.01
    crop: float = 0.8
    mean_floor: str | float | None = "start"
    min_separation: str | float | None = "auto"
    progress: bool = False

    def __post_init__(self):
        if _is_number(self.samples) and float(self.samples).is_integer() and self.samples >= 1:
            object.__setattr__(self, "samples", int(self.samples))
        else:
            raise _bad("samples", self.samples, "an integer >= 1")
        if self.objective not in OBJECTIVES:
            raise _bad("objective", self.objective, f"one of {', '.join(OBJECTIVES)}")
        grid = tuple(self.grid) if isinstance(self.grid, tuple | list) else None
        if grid is None or len(grid) != 2 or not all(_is_count(g, 1) for g in grid):
            raise _bad("grid", self.grid, "two integers >= 1 (width, height)")
        object.__setattr__(self, "grid", tuple(int(g) for g in grid))
        for name, least in (("width", 2), ("refine_steps", 1)):
            if not _is_count(getattr(self, name), least):
                raise _bad(name, getattr(self, name), f"an integer >= {least}")
        for name in ("duration", "focal_distance", "occluder_distance"):
            v = getattr(self, name)
            if v is not None and not (_is_number(v) and v > 0):
                raise _bad(name, v, "None or a number > 0")
        if not (_is_number(self.spread_weight) and self.spread_weight >= 0):
            raise _bad("spread_weight", self.spread_weight, "a number >= 0")
        if not (_is_number(self.blur) and self.blur > 0):
            raise _bad("blur", self.blur, "a number > 0 (m at 1 m)")
        if not (_is_number(self.crop) and 0 < self.crop <= 1):
            raise _bad("crop", self.crop, "a number in (0, 1]")
        if not isinstance(self.refine, bool | np.bool_) or not isinstance(self.progress, bool | np.bool_):
            name = "refine" if not isinstance(self.refine, bool | np.bool_) else "progress"
            raise _bad(name, getattr(self, name), "True or False")
        mf = self.mean_floor
        if not (mf is None or mf in ("references", "start") or (_is_number(mf) and 0.0 <= mf <= 1.0)):
            raise _bad("mean_floor", mf, "'references', 'start', None or a number in [0, 1]")
        ms = self.min_separation
        if not (ms is None or ms == "auto" or (_is_number(ms) and ms >= 0.0)):
            raise _bad("min_separation", ms, "'auto', None or a number >= 0 (m)")


def _options(options: PlanOptions | None, kwargs: dict) -> PlanOptions:
    """`options` (default PlanOptions()) with the keywords replaced; an unknown keyword raises TypeError."""
    fields = [f.name for f in dataclasses.fields(PlanOptions)]
    unknown = sorted(set(kwargs) - set(fields))
    if unknown:
        raise TypeError(f"plan() got unknown option(s) {', '.join(unknown)}; PlanOptions has {', '.join(fields)}")
    if options is None:
        return PlanOptions(**kwargs)
    if not isinstance(options, PlanOptions):
        raise TypeError(f"options must be a PlanOptions, got {type(options).__name__}")
    return dataclasses.replace(options, **kwargs) if kwargs else options


# ------------------------------------------------------------------------------------------ objectives


@jax.jit(static_argnames=("objective",))
def _score(V, F, w, prior, prior_framed, objective: str, spread_weight: float | Real[ArrayLike, ""],
           floor: float | Real[ArrayLike, ""] = -math.inf, prior_views: float | Real[ArrayLike, ""] = 0.0):
    """Exact objective value and its parts for a (N, P) visibility matrix V and framing matrix F.

    A point's visibility is its count of seeing views over the views that frame it (F), as the integral
    averages each pixel over the views covering it: a view that turns or shifts a point out of its image does
    not count as occluding it. `visible_samples`: the mean over points of the count over all N (+ prior_views)
    views. Coverage: seen fraction + MEAN_WEIGHT * visible_samples, less MEAN_FLOOR_PENALTY per unit of mean
    visibility below `floor`.
    """
    V = jnp.asarray(V, jnp.float32)
    counts = V.sum(0) + prior
    wsum = jnp.maximum(w.sum(), 1e-12)
    per = counts / jnp.maximum(jnp.asarray(F, jnp.float32).sum(0) + prior_framed, 1.0)
    mean = (w * per).sum() / wsum
    std = jnp.sqrt(jnp.maximum((w * (per - mean) ** 2).sum() / wsum, 0.0))
    seen = (w * (counts >= 0.5)).sum() / wsum
    seen2 = (w * (counts >= 1.5)).sum() / wsum
    samples = (w * counts).sum() / wsum / jnp.maximum(V.shape[0] + prior_views, 1.0)
    noise = (w / jnp.maximum(counts, 1.0)).sum() / wsum
    if objective == "coverage":
        value = seen + MEAN_WEIGHT * (1.0 - noise) - MEAN_FLOOR_PENALTY * jnp.maximum(floor - mean, 0.0)
    else:
        value = mean - spread_weight * std
    return {"objective_value": value, "seen_fraction": seen, "seen_twice_fraction": seen2, "mean_visibility": mean,
            "std_visibility": std, "visible_samples": samples, "noise": noise}


def _host(d: dict) -> dict:
    return {k: float(v) for k, v in d.items()}


@jax.jit(static_argnames=("n", "objective"))
def greedy_selection(V: Bool[ArrayLike, "c p"] | Float[ArrayLike, "c p"], w: Float[ArrayLike, " p"],
                     prior: Float[ArrayLike, " p"], n: int, objective: str = "coverage",
                     spread_weight: float | Real[ArrayLike, ""] = 1.0, prior_views: int | Real[ArrayLike, ""] = 0,
                     framed: Bool[ArrayLike, "c p"] | Float[ArrayLike, "c p"] | None = None,
                     prior_framed: Float[ArrayLike, " p"] | None = None,
                     valid: Bool[ArrayLike, " c"] | None = None, near: Bool[ArrayLike, "c c"] | None = None):
    """Greedy next-best-view: indices (n,) into the candidates, each maximising the objective's gain.

    Coverage gain of a candidate: sum over the points it sees of w * 0.3^count (count < 3) plus a tie-break
    on its visibility; contrast: the new mean - spread_weight * std of the per-point visibility (seeing views
    over framing views, `framed` (C, P); default: every candidate frames every point, and the prior scan
    `prior_views` views), all candidates at once. A candidate is taken at most once; one where `valid` (C,)
    is False (padding) never (n must not exceed the valid count); with `near` (C, C), one closer than the
    minimum separation to a view already taken only where no other is left.
    """
    V = V.astype(jnp.float32)
    F = jnp.ones_like(V) if framed is None else jnp.asarray(framed, jnp.float32)
    f0 = jnp.full(V.shape[1], float(prior_views), jnp.float32) if prior_framed is None else prior_framed
    vw = V @ w
    wsum = jnp.maximum(w.sum(), 1e-12)

    def step(i, carry):
        counts, frames, taken, idx, *rest = carry
        crowd = rest[0] if rest else None
        if objective == "coverage":
            unit = w * jnp.where(counts < 2.5, COUNT_DECAY**counts, 0.0)
            gain = V @ unit + VIS_TIEBREAK * vw / wsum
        else:
            per = (counts[None] + V) / jnp.maximum(frames[None] + F, 1.0)  # (C, P): each candidate added
            mean = per @ w / wsum
            var = jnp.maximum((per**2) @ w / wsum - mean**2, 0.0)
            gain = mean - spread_weight * jnp.sqrt(var + 1e-12)
        if near is not None:
            gain = gain - SEPARATION_PENALTY * crowd
        gain = jnp.where(taken, -jnp.inf, gain)
        j = jnp.argmax(gain)
        if near is not None:
            return counts + V[j], frames + F[j], taken.at[j].set(True), idx.at[i].set(j), crowd | near[j]
        return counts + V[j], frames + F[j], taken.at[j].set(True), idx.at[i].set(j)

    taken0 = jnp.zeros(V.shape[0], bool) if valid is None else ~jnp.asarray(valid, bool)
    init = (prior.astype(jnp.float32), f0, taken0, jnp.zeros(n, jnp.int32))
    if near is not None:
        init = (*init, jnp.zeros(V.shape[0], bool))
    return jax.lax.fori_loop(0, n, step, init)[3]


@jax.jit(static_argnames=("passes",))
def exchange_improve(V: Bool[ArrayLike, "c p"] | Float[ArrayLike, "c p"],
                     F: Bool[ArrayLike, "c p"] | Float[ArrayLike, "c p"], w: Float[ArrayLike, " p"],
                     prior: Float[ArrayLike, " p"], prior_framed: Float[ArrayLike, " p"], idx,
                     valid: Bool[ArrayLike, " c"], floor, near: Bool[ArrayLike, "c c"] | None = None,
                     passes: int = 4):
    """Exchange local search for the coverage objective: each selected view in turn is replaced by the candidate
    that maximises the exact objective with the others fixed (never lowers it).

    The objective (`_score`): seen fraction + MEAN_WEIGHT * visible samples (the mean over points of the
    fraction of all n + prior_views views that see it) - MEAN_FLOOR_PENALTY * max(0, floor - mean visibility),
    a point's visibility being its seeing views over its framing views (V, F: (C, P); prior counts of a first
    scan added). Below the floor a view trades coverage for visibility; above it coverage comes first and the
    visible samples break ties. `floor` = -inf: no floor. Candidates where `valid` is False are never taken;
    with `near` (C, C): candidate pairs closer than the minimum separation, a candidate near another selected
    view is taken only where no other is left.
    Returns the indices (n,).
    """
    V = V.astype(jnp.float32)
    F = F.astype(jnp.float32)
    wsum = jnp.maximum(w.sum(), 1e-12)
    wn = w / wsum
    cand = jnp.arange(V.shape[0])
    nearf = None if near is None else jnp.asarray(near, jnp.float32)

    def value(counts, frames):
        mean = (counts / jnp.maximum(frames, 1.0)) @ wn
        seen = (counts >= 0.5).astype(jnp.float32) @ wn
        noise = (1.0 / jnp.maximum(counts, 1.0)) @ wn
        return seen + MEAN_WEIGHT * (1.0 - noise) - MEAN_FLOOR_PENALTY * jnp.maximum(floor - mean, 0.0)

    def slot(k, carry):
        idx, taken, counts, frames = carry
        i = k % idx.shape[0]
        c0, f0 = counts - V[idx[i]], frames - F[idx[i]]
        gain = value(c0[None] + V, f0[None] + F)  # (C,): each candidate in slot i
        if near is not None:
            crowd = nearf[:, idx].sum(1) - nearf[:, idx[i]]  # selected views near each candidate, slot i's aside
            gain = gain - SEPARATION_PENALTY * (crowd > 0.5)
        gain = jnp.where(taken & (cand != idx[i]), -jnp.inf, gain)
        j = jnp.argmax(gain)
        j = jnp.where(gain[j] > gain[idx[i]] + 1e-7, j, idx[i])  # keep the view unless strictly better
        return idx.at[i].set(j), taken.at[idx[i]].set(False).at[j].set(True), c0 + V[j], f0 + F[j]

    taken = (~jnp.asarray(valid, bool)).at[idx].set(True)
    init = (idx, taken, V[idx].sum(0) + prior, F[idx].sum(0) + prior_framed)
    return jax.lax.fori_loop(0, passes * idx.shape[0], slot, init)[0]


def _min_separation(cand, pivot: float, samples: int, choice) -> float:
    """The minimum separation (m) of the planned camera centres: `choice` metres, or for "auto"
    SEPARATION_FACTOR * sqrt(area / samples), the area that of the convex hull of the candidates' centres."""
    if choice is None:
        return 0.0
    if choice != "auto":
        return float(choice)
    xy = np.asarray(poses_from_params(jnp.asarray(cand, jnp.float32), pivot).translation, np.float64)[:, :2]
    try:
        from scipy.spatial import ConvexHull

        area = float(ConvexHull(xy).volume)
    except Exception:  # fewer than three distinct centres, or all on a line: no area to spread over
        return 0.0
    return SEPARATION_FACTOR * math.sqrt(area / max(samples, 1))


def _pad_candidates(V, F, block: int = CANDIDATE_BLOCK):
    """Pad (C, P) candidate matrices with empty rows to a multiple of `block`; returns (V, F, valid (C',))."""
    c = V.shape[0]
    cc = -(-c // block) * block
    pad = lambda a: jnp.concatenate([jnp.asarray(a), jnp.zeros((cc - c, a.shape[1]), jnp.asarray(a).dtype)])
    return pad(V), pad(F), jnp.arange(cc) < c



# ------------------------------------------------------------------------------------------ ordering


def _pair_times(q, pivot, limits):
    """(N, N) rest-to-rest times (s) between the poses of params q (N, 3): the slower of the camera centre's
    move and the pan's turn under the limits (v, a, w, alpha)."""
    T = poses_from_params(jnp.asarray(q, jnp.float32), pivot)
    c = np.asarray(T.translation, np.float64)
    a = np.asarray(q, np.float64)[:, 2]
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    ang = np.abs(a[:, None] - a[None])
    v, acc, w, alpha = limits
    return np.maximum(rest_to_rest_time(d, v, acc), rest_to_rest_time(ang, w, alpha))


def order_path(q, pivot: float, limits, *, start: int | None = None) -> np.ndarray:
    """Visiting order (N,) of poses q (N, 3): nearest neighbour from the pose nearest the centre, then 2-opt
    on the open path's total time (rest-to-rest segments under the limits)."""
    q = np.asarray(q, np.float64)
    n = q.shape[0]
    if n <= 2:
        return np.arange(n)
    D = _pair_times(q, pivot, limits)
    cur = int(np.argmin(np.linalg.norm(q, axis=1))) if start is None else int(start)
    order, left = [cur], set(range(n)) - {cur}
    while left:
        nxt = min(left, key=lambda j: D[cur, j])
        order.append(nxt)
        left.remove(nxt)
        cur = nxt
    order = np.array(order)
    improved = True
    while improved:
        improved = False
        for i in range(0, n - 2):
            for j in range(i + 2, n):
                a, b = order[i], order[i + 1]
                c = order[j]
                d = order[j + 1] if j + 1 < n else None
                old = D[a, b] + (D[c, d] if d is not None else 0.0)
                new = D[a, c] + (D[b, d] if d is not None else 0.0)
                if new < old - 1e-12:
                    order[i + 1 : j + 1] = order[i + 1 : j + 1][::-1]
                    improved = True
    return order



# ------------------------------------------------------------------------------------------ the plan


def _pose_rows(T: Pose) -> list[dict]:
    R = np.asarray(T.rotation, np.float64)
    t = np.asarray(T.translation, np.float64)
    return [{"translation_m": _rounded(t[i]), "rotation": _rounded(R[i], 7)} for i in range(t.shape[0])]


def _pose_of_rows(rows: list[dict]) -> Pose:
    R = np.asarray([r["rotation"] for r in rows], np.float32).reshape(-1, 3, 3)
    t = np.asarray([r["translation_m"] for r in rows], np.float32).reshape(-1, 3)
    return Pose(jnp.asarray(R), jnp.asarray(t))


def _rounded(a, digits: int = 6) -> list:
    return np.round(np.asarray(a, np.float64), digits).tolist()


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """A peering plan.

    Attributes:
        motion: the ordered poses `T_start_camera` (N,) with their sample times (s).
        params: (N, 3) family params (x, y, pan) in visiting order.
        objective: "coverage" or "contrast".
        predicted: the plan's exact measures: seen_fraction, mean_visibility, std_visibility, objective_value.
        references: reference motion name -> {aperture_m, seen_fraction, mean_visibility, std_visibility,
            objective_value} at the same sample count, each at the largest aperture the reach allows.
        start: {"name", ...measures} of the starting pattern (the best reference motion).
        stages: objective values after greedy, after refinement, and which result was kept.
        duration: s of the path; min_duration: shortest stop-at-each-pose time under the limits.
        joints: (N, J) joint trajectory (robot reach only, else None); joint_names; feasible: (N,) bool.
        robot_min_duration: the robot's uniform-retiming bound (`MotionPlan.min_duration`), or None.
        T_world_camera: (N,) camera poses in the robot's world (robot reach only).
        prior_views: views of a first scan the plan adds to (adaptive mode), else 0.
        timings: seconds per stage.
    """

    motion: Motion
    params: np.ndarray
    objective: str
    predicted: dict
    references: dict
    start: dict
    stages: dict
    duration: float
    min_duration: float
    joints: np.ndarray | None
    joint_names: tuple
    feasible: np.ndarray
    robot_min_duration: float | None
    T_world_camera: Pose | None
    prior_views: int
    timings: dict
    source: str = ""
    robot_name: str = ""

    @property
    def samples(self) -> int:
        return self.motion.samples

    def to_dict(self) -> dict:
        """JSON-ready: also a motion file for `peeropt simulate --motion` (keys `poses`, `frame_rate`); `from_dict`
        reads it back (poses to 1e-7, times to 0.1 ms, params to 1 um)."""
        out = {
            "source": self.source,
            "robot": self.robot_name,
            "objective": self.objective,
            "samples": self.samples,
            "prior_views": self.prior_views,
            "duration_s": self.duration,
            "min_duration_s": self.min_duration,
            "robot_min_duration_s": self.robot_min_duration,
            "seen_fraction": self.predicted["seen_fraction"],
            "mean_visibility": self.predicted["mean_visibility"],
            "std_visibility": self.predicted["std_visibility"],
            "predicted": self.predicted,
            "references": self.references,
            "start": self.start,
            "stages": self.stages,
            "timings_s": self.timings,
            "frame": "T_start_camera: camera i -> centre (nominal) camera frame, OpenCV axes, metres",
            "frame_rate": (self.samples - 1) / self.duration if self.duration > 0 and self.samples > 1 else 30.0,
            "times_s": _rounded(np.asarray(self.motion.times, np.float64), 4),
            "params": {"columns": ["x_m", "y_m", "pan_rad"], "values": _rounded(self.params)},
            "offsets_xy_m": _rounded(np.asarray(self.motion.offsets)),
            "poses": _pose_rows(self.motion.T_start_camera),
            "feasible": [bool(f) for f in self.feasible],
        }
        if self.joints is not None:
            out["joint_names"] = list(self.joint_names)
            out["joints_rad"] = _rounded(self.joints, 5)
        if self.T_world_camera is not None:
            out["T_world_camera"] = _pose_rows(self.T_world_camera)
        return out

    @staticmethod
    def from_dict(d: dict, *, source: str = "plan") -> Plan:
        """The Plan of a `to_dict` document (a plan JSON); a missing or malformed key raises PlanError naming it."""
        try:
            motion = Motion("plan", jnp.asarray(d["times_s"], jnp.float32), _pose_of_rows(d["poses"]),
                            jnp.asarray(np.asarray(d["offsets_xy_m"], np.float32).reshape(-1, 2)))
            joints = d.get("joints_rad")
            twc = d.get("T_world_camera")
            robot_min = d.get("robot_min_duration_s")
            return Plan(
                motion=motion,
                params=np.asarray(d["params"]["values"], np.float64).reshape(-1, 3),
                objective=str(d["objective"]),
                predicted=dict(d["predicted"]),
                references={k: dict(v) for k, v in d["references"].items()},
                start=dict(d["start"]),
                stages=dict(d["stages"]),
                duration=float(d["duration_s"]),
                min_duration=float(d["min_duration_s"]),
                joints=None if joints is None else np.asarray(joints, np.float64),
                joint_names=tuple(d.get("joint_names", ())),
                feasible=np.asarray(d["feasible"], bool),
                robot_min_duration=None if robot_min is None else float(robot_min),
                T_world_camera=None if twc is None else _pose_of_rows(twc),
                prior_views=int(d.get("prior_views", 0)),
                timings=dict(d.get("timings_s", {})),
                source=str(d.get("source", "")),
                robot_name=str(d.get("robot", "")),
            )
        except KeyError as exc:
            raise PlanError(f"{source}: not a plan document (no key {exc})") from exc
        except (TypeError, ValueError, AttributeError) as exc:
            raise PlanError(f"{source}: malformed plan document ({exc})") from exc


# ------------------------------------------------------------------------------------------ the visibility task


@dataclasses.dataclass(frozen=True, eq=False)
class VisibilityTask:
    """What the stages score poses against: target points, the camera, exact visibility and its surrogate.

    Attributes:
        points: the target points (`target_points`): `points_world` (P, 3) in the centre (start) frame, `weight`.
        intrinsics: the planning camera's intrinsics.
        visibility: params (N, 3) -> (seen and framed (N, P) bool, framed (N, P) bool), exact.
        field: the smooth occupancy field of the refinement (None: no refinement possible).
        prior, prior_framed: (P,) views of a first scan seeing / framing each point (zeros for a scene).
        prior_views: views of that scan (0 for a scene).
        source: "scene:<name>" or "recording:<source> occluder <z> m".
    """

    points: object
    intrinsics: object
    visibility: object
    field: OccupancyField | None
    prior: Float[Array, " p"]
    prior_framed: Float[Array, " p"]
    prior_views: int
    source: str

    @property
    def weight(self) -> Float[Array, " p"]:
        return self.points.weight

    def measures(self, V, F, options: PlanOptions, floor: float = -math.inf) -> dict:
        """The exact objective and its parts (`_score`) of a (N, P) visibility and framing matrix, as floats."""
        return _host(_score(V, F, self.weight, self.prior, self.prior_framed, options.objective,
                            options.spread_weight, floor, self.prior_views))

    def score(self, q, options: PlanOptions, floor: float = -math.inf) -> dict:
        """`measures` of the poses of params q (N, 3)."""
        return self.measures(*self.visibility(q), options, floor)


def _scene_task(scene, reach: ReachModel, *, grid, width, focal_distance, crop):
    """Exact visibility of the candidates for a procedural scene: model, target points, V (C, P)."""
    from .._scenes.model import Scene, load_scene
    from .._scenes.render import build_scene_model

    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    cam = scene.camera
    height = max(2, int(round(width * cam.height / cam.width)))
    intr = pinhole_from_fov(cam.fov_deg, width, height)
    # Bake the occluder layers over the union of every candidate view (the extreme ones bound it).
    cand = reach.candidates
    ext = cand[np.unique(np.concatenate([np.argmin(cand, 0), np.argmax(cand, 0)]))]
    model, cal = build_scene_model(scene, intr, poses_from_params(jnp.asarray(ext, jnp.float32), reach.pivot))
    zf = float(scene.target.distance_m if focal_distance is None else focal_distance)
    tp = target_points(zf, intr, grid=grid, model=model, crop=crop)
    return scene, model, cal, intr, tp, zf


def _field_extent(intr, zf):
    """Half extents (x0, x1, y0, y1) of the target grid's footprint per metre of depth."""
    fx, cx, cy = float(intr.fx), float(intr.cx), float(intr.cy)
    return (-cx / fx - 0.02, (intr.width - 1 - cx) / fx + 0.02, -cy / fx - 0.02, (intr.height - 1 - cy) / fx + 0.02)


def _visibility_fn(model, tp, intr, reach):
    def V_of(q):
        """(seen and framed (N, P), framed (N, P))."""
        T = poses_from_params(jnp.asarray(q, jnp.float32), reach.pivot)
        F = in_frustum(intr, T, tp.points_world)
        return visibility_matrix(model, tp.points_world, T) & F, F

    return V_of


def _field_visibility_fn(field_hard: OccupancyField, tp, intr, reach):
    def V_of(q):
        T = poses_from_params(jnp.asarray(q, jnp.float32), reach.pivot)
        v = soft_visibility(field_hard, tp.points_world, T.translation) > 0.5
        F = in_frustum(intr, T, tp.points_world)
        return v & F, F

    return V_of



def _refine_loss(z, args):
    """Minus the smooth objective of scaled params z (N, 3) plus the reach penalty."""
    field, pts, w, frustum, prior, sd, span, scale, pivot, coverage, spread_weight, frames, floor = args
    q = z * scale[None, :]
    T = poses_from_params(q, pivot)
    v = soft_visibility(field, pts, T.translation) * frustum
    wsum = jnp.maximum(w.sum(), 1e-12)
    per = (v.sum(0) + prior) / frames
    mean = (w * per).sum() / wsum
    miss = jnp.prod(1.0 - v, axis=0) * jnp.where(prior > 0.5, 0.0, 1.0)
    noise = (w / jnp.maximum(v.sum(0) + prior, 1.0)).sum() / wsum
    cover = 1.0 - (w * miss).sum() / wsum + MEAN_WEIGHT * (1.0 - noise) - MEAN_FLOOR_PENALTY * jax.nn.relu(floor - mean)
    var = (w * (per - mean) ** 2).sum() / wsum
    contrast = mean - spread_weight * jnp.sqrt(var + 1e-8)
    value = jnp.where(coverage, cover, contrast)
    penalty = jnp.sum(jax.nn.relu(1.0 - _sd_at(sd, span, q)) ** 2)  # a cell of margin inside the feasible grid
    return -value + 0.01 * penalty


def _pad_field(field: OccupancyField, layers: int = 6, block: int = 128) -> OccupancyField:
    """Pad a field to a fixed layer count and block-rounded raster (so one compilation serves many scenes);
    padded layers are empty and sit at depth 1e-3."""
    k, h, w = field.occupancy.shape
    kk, hh, ww = max(layers, k), -(-h // block) * block, -(-w // block) * block
    occ = jnp.zeros((kk, hh, ww), jnp.float32).at[:k, :h, :w].set(field.occupancy)
    pad = kk - k
    return OccupancyField(occ, jnp.concatenate([field.origin, jnp.zeros((pad, 2), jnp.float32)]),
                          jnp.concatenate([field.texel, jnp.ones(pad, jnp.float32)]),
                          jnp.concatenate([field.depth, jnp.full(pad, 1e-3, jnp.float32)]))


def _refine(q0, field: OccupancyField, tp, intr, reach: ReachModel, prior, prior_framed, objective, spread_weight,
            max_steps: int, floor: float = -1.0):
    """BFGS (optimistix) on the smooth surrogate with a reach penalty; returns refined params (N, 3)."""
    global _SOLVER
    import optimistix as optx

    if _SOLVER is None:  # one solver object: optimistix's compiled step is cached on it
        _SOLVER = optx.BFGS(rtol=1e-4, atol=1e-5)
    pts, w = tp.points_world, tp.weight
    frustum = in_frustum(intr, poses_from_params(jnp.asarray(q0, jnp.float32), reach.pivot), pts)
    scale = jnp.asarray([reach.span[0], reach.span[1], max(reach.span[2], 1e-3)], jnp.float32)
    args = (_pad_field(field), pts, w, frustum.astype(jnp.float32), prior, jnp.asarray(reach.signed_distance),
            jnp.asarray(reach.span, jnp.float32), scale, jnp.float32(reach.pivot), jnp.asarray(objective == "coverage"),
            jnp.float32(spread_weight), jnp.maximum(frustum.astype(jnp.float32).sum(0) + prior_framed, 1.0),
            jnp.float32(floor))
    z0 = jnp.asarray(q0, jnp.float32) / scale[None, :]
    sol = optx.minimise(_refine_loss, _SOLVER, z0, args, max_steps=max_steps, throw=False)
    z = jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, z0)
    return np.asarray(z * scale[None, :], np.float64)


_SOLVER = None



# ------------------------------------------------------------------------------------------ the stages


def visibility_task(target, reach: ReachModel, options: PlanOptions) -> VisibilityTask:
    """Stage: the task of a procedural Scene (or scene TOML path; exact occluder geometry) or of a Recording
    with occlusion masks (adaptive mode: an occluder layer estimated from the masks, the scan's views counted)."""
    from .._io.recordings import Recording

    if isinstance(target, Recording):
        if options.focal_distance is None:
            raise PlanError("planning from a recording needs focal_distance (the target depth, m)")
        return _recording_task(target, reach, grid=options.grid, focal_distance=float(options.focal_distance),
                               occluder_distance=options.occluder_distance, blur=options.blur, crop=options.crop)
    scene, model, _, intr, tp, zf = _scene_task(target, reach, grid=options.grid, width=options.width,
                                                focal_distance=options.focal_distance, crop=options.crop)
    field = occupancy_field(model, _field_extent(intr, zf), texel=0.004, blur=options.blur) if options.refine else None
    prior = jnp.zeros(tp.weight.shape[0], jnp.float32)
    return VisibilityTask(tp, intr, _visibility_fn(model, tp, intr, reach), field, prior, jnp.zeros_like(prior), 0,
                          f"scene:{scene.name}")


@dataclasses.dataclass(frozen=True, eq=False)
class References:
    """The reference motions at their largest apertures: params name -> (N, 3), their stacked visibility
    V, F (3N, P) in REFERENCE_MOTIONS order, measures name -> {aperture_m, ...}, the starting pattern's name
    and the coverage objective's floor on mean visibility (-inf: none)."""

    params: dict
    V: Array
    F: Array
    measures: dict
    start: str
    floor: float


def reference_stage(task: VisibilityTask, reach: ReachModel, options: PlanOptions) -> References:
    """Stage: score the reference motions (one visibility batch for the three), pick the starting pattern (the
    best in coverage then mean visibility, or in the contrast objective) and set the mean-visibility floor."""
    n = options.samples
    apertures = reach.max_apertures()
    params = {name: reach.reference_params(name, apertures[name], n) for name in REFERENCE_MOTIONS}
    V, F = task.visibility(np.concatenate([params[k] for k in REFERENCE_MOTIONS]))
    measures = {name: {"aperture_m": apertures[name], **task.measures(V[i * n:(i + 1) * n], F[i * n:(i + 1) * n],
                                                                      options)}
                for i, name in enumerate(REFERENCE_MOTIONS)}
    if options.objective == "coverage":
        start = max(REFERENCE_MOTIONS, key=lambda k: (measures[k]["seen_fraction"], measures[k]["mean_visibility"]))
    else:
        start = max(REFERENCE_MOTIONS, key=lambda k: measures[k]["objective_value"])
    floor, mf = -math.inf, options.mean_floor
    if options.objective == "coverage" and mf is not None:
        floor = (max(r["mean_visibility"] for r in measures.values()) if mf == "references" else
                 measures[start]["mean_visibility"] if mf == "start" else float(mf))
    return References(params, V, F, measures, start, floor)


@dataclasses.dataclass(frozen=True, eq=False)
class Candidates:
    """The candidate poses: params (C, 3) (the reach grid's feasible cells, then the reference motions' poses)
    and their exact visibility V and framing F (C, P)."""

    params: np.ndarray
    V: Array
    F: Array


def candidate_stage(task: VisibilityTask, reach: ReachModel, refs: References) -> Candidates:
    """Stage: the reach grid's candidates and the reference motions' poses (so the start is one choice)."""
    V, F = task.visibility(reach.candidates)
    return Candidates(np.concatenate([reach.candidates, *(refs.params[k] for k in REFERENCE_MOTIONS)]),
                      jnp.concatenate([V, refs.V]), jnp.concatenate([F, refs.F]))


@dataclasses.dataclass(frozen=True, eq=False)
class Selection:
    """The combinatorial stages' inputs: V, F padded to CANDIDATE_BLOCK rows, `valid` (C',) real rows, `near`
    (C', C') candidate pairs closer than `separation` m (None where no separation is kept)."""

    V: Array
    F: Array
    valid: Array
    near: Array | None
    separation: float


def selection_inputs(cands: Candidates, reach: ReachModel, options: PlanOptions) -> Selection:
    """Stage: pad the candidates and find their pairs closer than the minimum separation (coverage only)."""
    Vp, Fp, valid = _pad_candidates(cands.V, cands.F)
    q = cands.params
    separation = _min_separation(q, reach.pivot, options.samples,
                                 options.min_separation if options.objective == "coverage" else None)
    near = None
    if separation > 0:
        centres = np.asarray(poses_from_params(jnp.asarray(q, jnp.float32), reach.pivot).translation, np.float64)
        near = np.zeros((Vp.shape[0],) * 2, bool)
        near[: len(q), : len(q)] = np.linalg.norm(centres[:, None] - centres[None], axis=-1) < separation
        near = jnp.asarray(near)
    return Selection(Vp, Fp, valid, near, separation)


def initial_pattern(task: VisibilityTask, sel: Selection, options: PlanOptions, n: int) -> Array:
    """Stage: the greedy next-best-view choice of n candidate indices (`greedy_selection`)."""
    return greedy_selection(sel.V, task.weight, task.prior, n, options.objective, options.spread_weight,
                            task.prior_views, sel.F, task.prior_framed, sel.valid, sel.near)


def _aim(floor: float) -> float:
    """The floor the exchange and the refinement aim at: MEAN_FLOOR_MARGIN above it (-1: no floor)."""
    return floor + MEAN_FLOOR_MARGIN if math.isfinite(floor) else -1.0


def exchange_pass(task: VisibilityTask, sel: Selection, idx, floor: float) -> Array:
    """Stage (coverage): the exchange local search from indices idx (`exchange_improve`), aiming at `_aim(floor)`."""
    return exchange_improve(sel.V, sel.F, task.weight, task.prior, task.prior_framed, idx, sel.valid,
                            jnp.float32(_aim(floor)), sel.near)


def _chosen(params: np.ndarray, idx, samples: int) -> np.ndarray:
    """Params (samples, 3) of the chosen candidates; fewer candidates than samples repeat the first ones."""
    q = params[np.asarray(idx)]
    return np.concatenate([q, q[: samples - q.shape[0]]]) if q.shape[0] < samples else q


def refinement(q0: np.ndarray, task: VisibilityTask, reach: ReachModel, options: PlanOptions,
               floor: float) -> np.ndarray | None:
    """Stage: BFGS refinement of params q0 (N, 3) on the smooth surrogate, then projection: a refined pose outside
    the feasible grid's interior, or infeasible, keeps its value in q0. None where refinement is off."""
    if not options.refine or task.field is None:
        return None
    q = _refine(q0, task.field, task.points, task.intrinsics, reach, task.prior, task.prior_framed,
                options.objective, options.spread_weight, options.refine_steps, _aim(floor))
    inside = np.asarray(reach.sd_at(jnp.asarray(q, jnp.float32))) >= 0.0
    q = np.where(inside[:, None], q, q0)
    moved = np.flatnonzero(np.any(np.abs(q - q0) > 1e-9, axis=1))
    if moved.size:
        ok = reach.feasible(q[moved])
        q[moved[~ok]] = q0[moved[~ok]]
    return q


def keep_best(options: list[tuple[str, np.ndarray, dict]]) -> tuple[str, np.ndarray, dict]:
    """Stage: the (name, params, measures) of highest objective value; the first wins a tie."""
    return max(options, key=lambda o: o[2]["objective_value"])


def path_timing(q: np.ndarray, reach: ReachModel, duration: float | None):
    """Stage: visiting order (`order_path`) and sample times of a stop-at-each-pose path through params q (N, 3).

    Returns (params in visiting order (N, 3), times (N,) s from 0, min_duration s, duration s); `duration`
    None: the minimum under the limits; shorter than the minimum raises PlanError."""
    q = q[order_path(q, reach.pivot, reach.limits)]
    seg = np.array([_pair_times(q[i : i + 2], reach.pivot, reach.limits)[0, 1] for i in range(q.shape[0] - 1)])
    min_duration = float(seg.sum())
    if duration is None:
        duration = min_duration
    elif duration < min_duration * (1 - 1e-9):
        raise PlanError(f"the plan's {q.shape[0]} poses need at least {min_duration:.2f} s under the speed and "
                        f"acceleration limits; duration {duration:.2f} s is too short")
    times = np.concatenate([[0.0], np.cumsum(seg)]) * (duration / min_duration if min_duration > 0 else 1.0)
    return q, times, min_duration, float(duration)


def _motion_of(q: np.ndarray, times: np.ndarray, pivot: float) -> Motion:
    T_start_camera = poses_from_params(jnp.asarray(q, jnp.float32), pivot)
    return Motion("plan", jnp.asarray(times, jnp.float32), T_start_camera,
                  jnp.asarray(np.asarray(T_start_camera.translation)[:, :2], jnp.float32))


def robot_check(motion: Motion, q: np.ndarray, reach: ReachModel) -> dict:
    """Stage: per-pose feasibility and, for a robot reach, its joint trajectory (`Robot.check_motion`): the Plan
    fields joints, joint_names, feasible, robot_min_duration, T_world_camera."""
    if reach.robot is None:
        return dict(joints=None, joint_names=(), feasible=np.asarray(reach.feasible(q), bool),
                    robot_min_duration=None, T_world_camera=None)
    mp = reach.robot.check_motion(motion)
    return dict(joints=mp.joints, joint_names=tuple(reach.robot.joint_names), feasible=np.asarray(mp.feasible, bool),
                robot_min_duration=float(mp.min_duration), T_world_camera=mp.ik.T_world_camera)


class _StageClock:
    """Seconds per stage, and an optional progress bar over the stages."""

    def __init__(self, stages, progress: bool):
        self.timings: dict[str, float] = {}
        self._last = time.perf_counter()
        self._bar = None
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=len(stages), desc="plan", unit="stage")

    def done(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = round(now - self._last, 3)
        self._last = now
        if self._bar is not None:
            self._bar.set_postfix_str(name)
            self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def plan(scene_or_recording, robot, *, options: PlanOptions | None = None, **kwargs) -> Plan:
    """Choose `samples` reachable camera poses and order them into a path, maximising `objective`.

    Args:
        scene_or_recording: a procedural Scene (or scene TOML path): exact occluder geometry; or a Recording
            with occlusion masks (a first scan, real or simulated): adaptive mode, which estimates an occluder
            layer at `occluder_distance` from the masks and adds `samples` views where the scan left the
            target unseen (the scan's own views count as already taken).
        robot: a Robot, a robot config path, a reach description (.json), a PlanarReach or a ReachModel.
        options: a PlanOptions (default: PlanOptions()).
        **kwargs: PlanOptions fields (samples, duration, objective, ...), replacing those of `options`.

    Returns:
        Plan; its `predicted` measures are never worse than its `start` pattern's on the objective.
    """
    opt = _options(options, kwargs)
    clock = _StageClock(["reach", "references", "visibility", "greedy", "refine", "path"], opt.progress)
    reach = reach_model(robot)
    clock.done("reach")
    task = visibility_task(scene_or_recording, reach, opt)
    refs = reference_stage(task, reach, opt)
    clock.done("references")
    cands = candidate_stage(task, reach, refs)
    clock.done("visibility")
    sel = selection_inputs(cands, reach, opt)
    idx = initial_pattern(task, sel, opt, min(opt.samples, cands.params.shape[0]))
    if opt.objective == "coverage":
        idx = exchange_pass(task, sel, idx, refs.floor)
    q_greedy = _chosen(cands.params, idx, opt.samples)
    greedy = task.score(q_greedy, opt, refs.floor)
    clock.done("greedy")
    q_refined = refinement(q_greedy, task, reach, opt, refs.floor)
    refined = None if q_refined is None else task.score(q_refined, opt, refs.floor)
    clock.done("refine")
    # The start is scored with the floor too (it costs the start nothing when the floor is its own).
    choices = [("start", refs.params[refs.start], task.score(refs.params[refs.start], opt, refs.floor)),
               ("greedy", q_greedy, greedy)] + ([("refined", q_refined, refined)] if q_refined is not None else [])
    kept, q_best, best = keep_best(choices)
    q_best, times, min_duration, duration = path_timing(q_best, reach, opt.duration)
    motion = _motion_of(q_best, times, reach.pivot)
    robot_fields = robot_check(motion, q_best, reach)
    clock.done("path")
    clock.close()
    start = refs.measures[refs.start]
    stages = {"greedy": greedy["objective_value"], "kept": kept,
              "refined": None if refined is None else refined["objective_value"],
              "start": start["objective_value"], "candidates": int(cands.params.shape[0]),
              "mean_floor": refs.floor if math.isfinite(refs.floor) else None, "min_separation_m": sel.separation}
    return Plan(motion=motion, params=q_best, objective=opt.objective, predicted=best, references=refs.measures,
                start={"name": refs.start, **start}, stages=stages, duration=duration, min_duration=min_duration,
                **robot_fields, prior_views=task.prior_views, timings=clock.timings, source=task.source,
                robot_name=reach.name)


# ------------------------------------------------------------------------------------------ adaptive mode


def _recording_task(rec, reach: ReachModel, *, grid, focal_distance: float, occluder_distance, blur: float,
                    crop: float) -> VisibilityTask:
    """Adaptive planning from a first scan: occluder layer from its masks, prior counts per target point."""
    from .._geometry.cameras import Camera
    from .._geometry.surfaces import Plane
    from .._integrate.api import integrate
    from .visibility import mask_occupancy

    if rec.masks is None:
        raise PlanError(f"{rec.source or 'recording'}: adaptive planning needs occlusion masks (alpha)")
    mid = len(rec) // 2
    centre = rec.camera(mid)
    intr = centre.intrinsics
    if occluder_distance is None:
        occluder_distance = estimate_occluder_distance(rec, focal_distance)
    zo = float(occluder_distance)
    occ, _ = mask_occupancy(rec, zo, mid)
    fx, fy = float(intr.fx), float(intr.fy)
    if abs(fx - fy) > 1e-3 * fx:
        raise PlanError("adaptive planning assumes square pixels (fx = fy)")
    origin = jnp.asarray([[-float(intr.cx) / fx * zo, -float(intr.cy) / fy * zo]], jnp.float32)
    texel = jnp.asarray([zo / fx], jnp.float32)
    hard = OccupancyField(jnp.asarray((occ > 0.5).astype(np.float32))[None], origin, texel,
                          jnp.asarray([zo], jnp.float32))
    import cv2

    sigma = blur * zo / float(texel[0]) / max(zo, 1e-6) * zo
    soft = OccupancyField(jnp.asarray(cv2.GaussianBlur((occ > 0.5).astype(np.float32), (0, 0), sigma))[None],
                          origin, texel, jnp.asarray([zo], jnp.float32))
    tp = target_points(focal_distance, intr, grid=grid, crop=crop)  # in the centre (start) frame
    si = intr.resized(int(grid[0]), int(grid[1]))
    small = Camera(type(si)(si.fx / crop, si.fy / crop, si.cx, si.cy, si.width, si.height), centre.T_world_camera)
    alpha_rec = dataclasses.replace(rec, images=np.asarray(rec.masks, np.float32)[..., None], masks=None)
    out = integrate(alpha_rec, Plane.at_distance(focal_distance), small, alpha=False)
    prior = jnp.asarray((np.asarray(out.image[..., 0]) * np.asarray(out.weight)).reshape(-1), jnp.float32)
    prior_framed = jnp.asarray(np.asarray(out.weight).reshape(-1), jnp.float32)  # scan views framing each point
    V_of = _field_visibility_fn(hard, tp, intr, reach)
    return VisibilityTask(tp, intr, V_of, soft, prior, prior_framed, len(rec),
                          f"recording:{rec.source or ''} occluder {zo:.3f} m")


def estimate_occluder_distance(rec, focal_distance: float, *, depths: int = 16) -> float:
    """The depth (m, view frame of the middle camera) at which a recording's masks agree most: the plane
    where the largest fraction of the reprojected alpha is 0 in every covering view."""
    from .visibility import mask_occupancy

    zs = np.geomspace(0.15 * focal_distance, 0.9 * focal_distance, depths)
    scores = [float((mask_occupancy(rec, z, len(rec) // 2)[0] > 0.95).mean()) for z in zs]
    return float(zs[int(np.argmax(scores))])


def write_plan(p: Plan, path, *, force: bool = False) -> Path:
    """Write a plan's JSON (`Plan.to_dict`) atomically (refuses to overwrite without `force`)."""
    from .._io.files import atomic_path

    path = Path(path)
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(json.dumps(p.to_dict(), indent=1))
    return path


def load_plan(path) -> Plan:
    """Read a plan JSON written by `write_plan` (`Plan.from_dict`)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PlanError(f"{path}: unreadable plan ({exc})") from exc
    return Plan.from_dict(doc, source=str(path))
