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
import math
import os
import time
import weakref
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._errors import PeeroptError
from .._geometry.cameras import Pose, pinhole_from_fov
from .._geometry.motions import Motion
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
    "PlanarReach",
    "ReachModel",
    "reach_model",
    "poses_from_params",
    "greedy_selection",
    "exchange_improve",
    "order_path",
    "plan",
    "write_plan",
    "estimate_occluder_distance",
    "REFERENCE_MOTIONS",
    "OBJECTIVES",
]

REFERENCE_MOTIONS = ("rotation", "horizontal", "diagonal")
OBJECTIVES = ("coverage", "contrast")
COUNT_DECAY = 0.3  # coverage: a point's k-th view is worth 0.3^(k-1) of its first (k <= 3)
VIS_TIEBREAK = 1e-3  # greedy coverage: weight of a candidate's visibility (breaks ties only)
# Coverage objective = seen fraction + 0.05 * the mean fraction of all views seeing a point (visible samples per
# view; a view not framing the point counts as not seeing it): a point of coverage outweighs 0.2 of it, so
# coverage comes first and the visible samples decide among equally covering plans. The samples, not the mean
# visibility over framing views, are the tie-break: the latter rewards turned views that frame only part of the
# target (and leave the integral there with fewer samples); it is bounded below by the floor instead.
MEAN_WEIGHT = 0.05
# The coverage objective's floor on mean visibility (`plan(mean_floor=...)`): each unit of mean visibility below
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


class PlanError(PeeroptError, ValueError):
    """A plan cannot be made as asked (no reachable candidate, duration too short, bad arguments)."""


# ------------------------------------------------------------------------------------------ the pose family


@jax.jit
def poses_from_params(q: Float[Array, "b 3"], pivot: float) -> Pose:
    """`T_start_camera` (B,) of params q = (x, y, pan): turn by pan about the vertical axis through a pivot
    `pivot` m behind the camera, then shift by (x, y) in the turned camera's image plane. Jit-able."""
    q = jnp.asarray(q)
    x, y, a = q[:, 0], q[:, 1], q[:, 2]
    c, s = jnp.cos(a), jnp.sin(a)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    R = jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1), jnp.stack([-s, z, c], -1)], -2)
    centre = jnp.stack([pivot * s + c * x, y, pivot * c - pivot - s * x], -1)
    return Pose(R, centre)


def _segment_time(distance, v_max, a_max):
    """Rest-to-rest time over `distance` (array) under speed and acceleration limits (bang-bang)."""
    d = np.asarray(distance, np.float64)
    short = d <= v_max**2 / a_max
    return np.where(short, 2.0 * np.sqrt(np.maximum(d, 0.0) / a_max), d / v_max + v_max / a_max)


# ------------------------------------------------------------------------------------------ reach


@dataclasses.dataclass(frozen=True)
class PlanarReach:
    """A reach given as a polygon of camera centres in the motion plane (no robot model needed).

    boundary: (K, 2) polygon of (camera x, camera y) metres about the nominal camera; max_pan: largest
    |pan| (rad) of the pose family; pivot_distance: pivot of the rotation (m); limits: base speed limits.
    """

    boundary: np.ndarray
    max_pan: float = math.radians(20.0)
    pivot_distance: float = 0.4
    max_linear_speed: float = 0.3
    max_linear_accel: float = 1.0
    max_angular_speed: float = 0.6
    max_angular_accel: float = 2.0

    @staticmethod
    def from_description(path_or_dict) -> PlanarReach:
        """From a reach description (`peeropt reach --out reach.json`): its motion-plane boundary, pan limits
        and rotation pivot (speed limits default to those of LimitsConfig)."""
        import json

        d = path_or_dict if isinstance(path_or_dict, dict) else json.loads(Path(path_or_dict).read_text())
        try:
            boundary = np.asarray(d["motion_plane"]["boundary"], np.float64)
            pan = d.get("axes", {}).get("pan", [-math.radians(20), math.radians(20)])
            pivot = d.get("reference_motions", {}).get("rotation", {}).get("pivot_distance", 0.4)
        except (KeyError, TypeError, AttributeError) as exc:
            raise PlanError(f"{path_or_dict}: not a reach description ({exc})") from exc
        return PlanarReach(boundary, float(min(abs(pan[0]), abs(pan[1]))), float(pivot))

    @staticmethod
    def disc(radius: float, **kw) -> PlanarReach:
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        return PlanarReach(np.stack([radius * np.cos(a), radius * np.sin(a)], 1), **kw)


class ReachModel:
    """Feasibility of family params, the grid of feasible candidates, speed limits, and the robot (if any)."""

    def __init__(self, source, *, grid: tuple[int, int, int] = (21, 17, 7), span=(0.25, 0.2, 0.5)):
        self.source = source
        self.robot = None if isinstance(source, PlanarReach) else source
        if self.robot is not None:
            cfg = self.robot.config
            lim = cfg.limits
            self.pivot = float(cfg.reach.pivot_distance)
            self.limits = (lim.max_linear_speed, lim.max_linear_accel, lim.max_angular_speed, lim.max_angular_accel)
            self.name = cfg.name
        else:
            self.pivot = float(source.pivot_distance)
            self.limits = (source.max_linear_speed, source.max_linear_accel, source.max_angular_speed,
                           source.max_angular_accel)
            self.name = "polygon"
            bx, by = np.abs(np.asarray(source.boundary)).max(0)
            span = (1.05 * bx, 1.05 * by, min(span[2], 1.05 * source.max_pan))
        Q, ok = self._grid(span, grid)
        if self.robot is not None and ok.any():
            # Fit the grid to the robot's reach: the feasible cells' extent plus one cell (where the true edge
            # may lie), so that the same number of grid points samples the reach more densely.
            step = np.array([2 * s / (n - 1) for s, n in zip(self.span, grid, strict=True)])
            Q, ok = self._grid(np.abs(Q[ok.reshape(-1)]).max(0) + step, grid)
        self.grid_feasible = ok
        self.candidates = Q[ok.reshape(-1)]
        if self.candidates.shape[0] == 0:
            raise PlanError(f"reach of {self.name}: no feasible pose on the candidate grid")
        from scipy.ndimage import distance_transform_edt

        # Signed distance (grid cells) to the feasible set's edge: the reach constraint of the refinement.
        self.signed_distance = (distance_transform_edt(ok) - distance_transform_edt(~ok)).astype(np.float32)
        self._apertures: dict = {}

    def _grid(self, span, grid):
        """Set span and axes to a (x, y, pan) grid of half-widths `span`; returns its points (G, 3) and their
        feasibility reshaped to `grid`."""
        self.span = tuple(float(s) for s in span)
        self.axes = [np.linspace(-s, s, n) for s, n in zip(self.span, grid, strict=True)]
        Q = np.stack(np.meshgrid(*self.axes, indexing="ij"), -1).reshape(-1, 3)
        return Q, self.feasible(Q).reshape(grid)

    def feasible(self, q) -> np.ndarray:
        """(B,) whether each param row (x, y, pan) is a reachable camera pose."""
        q = np.asarray(q, np.float64).reshape(-1, 3)
        if self.robot is None:
            from .._robot.reach import inside_boundary

            T = poses_from_params(jnp.asarray(q, jnp.float32), self.pivot)
            xy = np.asarray(T.translation)[:, :2]
            return inside_boundary(self.source.boundary, xy) & (np.abs(q[:, 2]) <= self.source.max_pan + 1e-9)
        T_start_camera = poses_from_params(jnp.asarray(q, jnp.float32), self.pivot)
        b = q.shape[0]
        T0 = self.robot.T_world_camera_nominal
        T_world_start = Pose(jnp.broadcast_to(T0.rotation, (b, 3, 3)), jnp.broadcast_to(T0.translation, (b, 3)))
        T_world_base = self.robot.base_poses_for_camera(T_world_start.compose(T_start_camera))
        return np.asarray(self.robot.solve_ik(T_world_base).feasible)

    def sd_at(self, q):
        """Signed distance (grid cells, + inside) of params q (B, 3), trilinear on the grid. Jit-able."""
        return _sd_at(jnp.asarray(self.signed_distance), jnp.asarray(self.span, jnp.float32), q)

    def reference_params(self, name: str, aperture: float, samples: int) -> np.ndarray:
        """Family params (N, 3) of a reference motion at an aperture."""
        s = np.linspace(-0.5, 0.5, samples) if samples > 1 else np.zeros(1)
        if name == "horizontal":
            return np.stack([aperture * s, 0 * s, 0 * s], 1)
        if name == "diagonal":
            r = aperture * s / math.sqrt(2.0)
            return np.stack([r, r, 0 * s], 1)
        if name == "rotation":
            theta = 2.0 * math.asin(min(1.0, aperture / (2 * self.pivot))) * s
            return np.stack([0 * s, 0 * s, theta], 1)
        raise PlanError(f"unknown reference motion {name!r}; expected one of {', '.join(REFERENCE_MOTIONS)}")

    def max_apertures(self, samples: int = 9) -> dict[str, float]:
        """Largest aperture (m) of each reference motion with every sample reachable (two-pass grid search,
        all motions in one batch per pass)."""
        if samples in self._apertures:
            return self._apertures[samples]
        upper = {"horizontal": 2 * self.span[0], "diagonal": 2 * math.hypot(self.span[0], self.span[1]),
                 "rotation": 2 * self.pivot * math.sin(min(self.span[2], math.pi / 2 - 1e-3) / 2) * 2}
        upper["rotation"] = min(upper["rotation"], 2 * self.pivot)
        lo = {k: 0.0 for k in REFERENCE_MOTIONS}
        step = {k: upper[k] / 24 for k in REFERENCE_MOTIONS}
        for _ in range(2):
            rows = []
            for k in REFERENCE_MOTIONS:
                for i in range(1, 25):
                    rows.append(self.reference_params(k, lo[k] + step[k] * i, samples))
            ok = self.feasible(np.concatenate(rows)).reshape(len(REFERENCE_MOTIONS), 24, samples).all(-1)
            for j, k in enumerate(REFERENCE_MOTIONS):
                first_bad = 24 if ok[j].all() else int(np.argmin(ok[j]))
                lo[k] = lo[k] + step[k] * first_bad
                step[k] = step[k] / 24
        self._apertures[samples] = {k: float(v) for k, v in lo.items()}
        return self._apertures[samples]


def _sd_at(sd: Float[Array, "a b c"], span: Float[Array, 3], q: Float[Array, "n 3"]):
    coords = [(q[:, i] + span[i]) / (2 * span[i]) * (sd.shape[i] - 1) for i in range(3)]
    return jax.scipy.ndimage.map_coordinates(sd, coords, order=1, mode="nearest")


_REACH_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_POLY_CACHE: dict = {}


def reach_model(robot) -> ReachModel:
    """The ReachModel of a Robot, a robot config path (.toml), a reach description (.json, fixed-orientation
    polygon), a PlanarReach or a ReachModel (cached per robot)."""
    if isinstance(robot, ReachModel):
        return robot
    if isinstance(robot, PlanarReach):
        key = (robot.boundary.tobytes(), robot.max_pan, robot.pivot_distance)
        if key not in _POLY_CACHE:
            _POLY_CACHE[key] = ReachModel(robot)
        return _POLY_CACHE[key]
    if isinstance(robot, str | os.PathLike):
        if Path(robot).suffix.lower() == ".json":
            return reach_model(PlanarReach.from_description(robot))
        from .._robot.model import load_robot

        robot = load_robot(robot)
    if robot not in _REACH_CACHE:
        _REACH_CACHE[robot] = ReachModel(robot)
    return _REACH_CACHE[robot]


# ------------------------------------------------------------------------------------------ objectives


@jax.jit(static_argnames=("objective",))
def _score(V, F, w, prior, prior_framed, objective: str, spread_weight: float, floor: float = -math.inf,
           prior_views: float = 0.0):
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
def greedy_selection(V: Float[Array, "c p"], w: Float[Array, " p"], prior: Float[Array, " p"], n: int,
                     objective: str = "coverage", spread_weight: float = 1.0, prior_views: int = 0,
                     framed: Float[Array, "c p"] | None = None, prior_framed: Float[Array, " p"] | None = None,
                     valid: Bool[Array, " c"] | None = None, near: Bool[Array, "c c"] | None = None):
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
def exchange_improve(V: Float[Array, "c p"], F: Float[Array, "c p"], w: Float[Array, " p"],
                     prior: Float[Array, " p"], prior_framed: Float[Array, " p"], idx, valid: Bool[Array, " c"],
                     floor, near: Bool[Array, "c c"] | None = None, passes: int = 4):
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
    T = poses_from_params(jnp.asarray(q, jnp.float32), pivot)
    c = np.asarray(T.translation, np.float64)
    a = np.asarray(q, np.float64)[:, 2]
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    ang = np.abs(a[:, None] - a[None])
    v, acc, w, alpha = limits
    return np.maximum(_segment_time(d, v, acc), _segment_time(ang, w, alpha))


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
        """JSON-ready: also a motion file for `peeropt simulate --motion` (keys `poses`, `frame_rate`)."""
        R = np.asarray(self.motion.T_start_camera.rotation, np.float64)
        t = np.asarray(self.motion.T_start_camera.translation, np.float64)
        times = np.asarray(self.motion.times, np.float64)
        rnd = lambda a, d=6: np.round(np.asarray(a, np.float64), d).tolist()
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
            "times_s": rnd(times, 4),
            "params": {"columns": ["x_m", "y_m", "pan_rad"], "values": rnd(self.params)},
            "offsets_xy_m": rnd(np.asarray(self.motion.offsets)),
            "poses": [{"translation_m": rnd(t[i]), "rotation": rnd(R[i], 7)} for i in range(self.samples)],
            "feasible": [bool(f) for f in self.feasible],
        }
        if self.joints is not None:
            out["joint_names"] = list(self.joint_names)
            out["joints_rad"] = rnd(self.joints, 5)
        return out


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
    q = z * scale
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
    z0 = jnp.asarray(q0, jnp.float32) / scale
    sol = optx.minimise(_refine_loss, _SOLVER, z0, args, max_steps=max_steps, throw=False)
    z = jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, z0)
    return np.asarray(z * scale, np.float64)


_SOLVER = None


def plan(
    scene_or_recording,
    robot,
    *,
    samples: int = 30,
    duration: float | None = None,
    objective: str = "coverage",
    spread_weight: float = 1.0,
    grid: tuple[int, int] = (64, 48),
    width: int = 160,
    focal_distance: float | None = None,
    occluder_distance: float | None = None,
    refine: bool = True,
    refine_steps: int = 40,
    blur: float = 0.01,
    crop: float = 0.8,
    mean_floor: str | float | None = "start",
    min_separation: str | float | None = "auto",
    progress: bool = False,
) -> Plan:
    """Choose `samples` reachable camera poses and order them into a path, maximising `objective`.

    Args:
        scene_or_recording: a procedural Scene (or scene TOML path): exact occluder geometry; or a Recording
            with occlusion masks (a first scan, real or simulated): adaptive mode, which estimates an occluder
            layer at `occluder_distance` from the masks and adds `samples` views where the scan left the
            target unseen (the scan's own views count as already taken).
        robot: a Robot, a robot config path, a PlanarReach or a ReachModel.
        samples: N poses to plan.
        duration: seconds the path may take (default: its minimum under the limits); too short raises PlanError.
        objective: "coverage" (with masking) or "contrast" (without; mean - spread_weight * std).
        grid: (width, height) of the target point grid; width: image width (px) of the scene's camera at
            which the occluders are baked for planning.
        focal_distance: the target depth (default: the scene's target distance; required for recordings).
        occluder_distance: recordings: depth of the occluder layer (default: estimated from the masks).
        refine: run the continuous refinement; refine_steps: its BFGS steps; blur: surrogate blur (m at 1 m).
        crop: the target points cover this central fraction of the centre view (see `target_points`).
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

    Returns:
        Plan; its `predicted` measures are never worse than its `start` pattern's on the objective.
    """
    from .._io.recordings import Recording

    if objective not in OBJECTIVES:
        raise PlanError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if int(samples) != samples or samples < 1:
        raise PlanError(f"samples must be a positive integer, got {samples}")
    samples = int(samples)
    if not (mean_floor is None or mean_floor in ("references", "start") or (isinstance(mean_floor, int | float)
                                                            and not isinstance(mean_floor, bool)
                                                            and 0.0 <= mean_floor <= 1.0)):
        raise PlanError(f"mean_floor must be 'references', 'start', None or a number in [0, 1], got {mean_floor!r}")
    if not (min_separation is None or min_separation == "auto" or (isinstance(min_separation, int | float)
                                                                    and not isinstance(min_separation, bool)
                                                                    and min_separation >= 0.0)):
        raise PlanError(f"min_separation must be 'auto', None or a number >= 0 (m), got {min_separation!r}")
    stages = ["reach", "references", "visibility", "greedy", "refine", "path"]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(stages), desc="plan", unit="stage")
    timings: dict[str, float] = {}
    clock = [time.perf_counter()]

    def done(name):
        now = time.perf_counter()
        timings[name] = round(now - clock[0], 3)
        clock[0] = now
        if bar is not None:
            bar.set_postfix_str(name)
            bar.update(1)

    reach = reach_model(robot)
    done("reach")
    cand = reach.candidates
    prior_views = 0
    if isinstance(scene_or_recording, Recording):
        rec = scene_or_recording
        if focal_distance is None:
            raise PlanError("planning from a recording needs focal_distance (the target depth, m)")
        setup = _recording_task(rec, reach, grid=grid, focal_distance=float(focal_distance),
                                occluder_distance=occluder_distance, blur=blur, crop=crop)
        tp, intr, V_of, field, prior, prior_framed, prior_views, source = setup
        zf = float(focal_distance)
    else:
        scene, model, cal, intr, tp, zf = _scene_task(scene_or_recording, reach, grid=grid, width=width,
                                                      focal_distance=focal_distance, crop=crop)
        V_of = _visibility_fn(model, tp, intr, reach)
        field = occupancy_field(model, _field_extent(intr, zf), texel=0.004, blur=blur) if refine else None
        prior = jnp.zeros(tp.weight.shape[0], jnp.float32)
        prior_framed = jnp.zeros_like(prior)
        source = f"scene:{scene.name}"
    w = tp.weight

    def score(q, floor=-math.inf):
        return _host(_score(*V_of(q), w, prior, prior_framed, objective, spread_weight, floor, prior_views))

    apertures = reach.max_apertures()
    ref_params = {name: reach.reference_params(name, apertures[name], samples) for name in REFERENCE_MOTIONS}
    Vr, Fr = V_of(np.concatenate([ref_params[k] for k in REFERENCE_MOTIONS]))  # one batch for the three
    references = {}
    for i, name in enumerate(REFERENCE_MOTIONS):
        part = slice(i * samples, (i + 1) * samples)
        references[name] = {"aperture_m": apertures[name], **_host(_score(
            Vr[part], Fr[part], w, prior, prior_framed, objective, spread_weight, prior_views=prior_views))}
    if objective == "coverage":  # the best reference in the two measures, coverage first
        start_name = max(REFERENCE_MOTIONS, key=lambda k: (references[k]["seen_fraction"],
                                                           references[k]["mean_visibility"]))
    else:
        start_name = max(REFERENCE_MOTIONS, key=lambda k: references[k]["objective_value"])
    floor = -math.inf
    if objective == "coverage" and mean_floor is not None:
        floor = (max(r["mean_visibility"] for r in references.values()) if mean_floor == "references" else
                 references[start_name]["mean_visibility"] if mean_floor == "start" else float(mean_floor))
    done("references")

    # The candidates: the reach grid and the reference motions' poses (so the start pattern is one choice).
    cand = np.concatenate([cand, *(ref_params[k] for k in REFERENCE_MOTIONS)])
    V, F = V_of(cand[: reach.candidates.shape[0]])
    V, F = jnp.concatenate([V, Vr]), jnp.concatenate([F, Fr])
    done("visibility")

    n_pick = min(samples, cand.shape[0])
    Vp, Fp, valid = _pad_candidates(V, F)
    separation = _min_separation(cand, reach.pivot, samples, min_separation if objective == "coverage" else None)
    near = None
    if separation > 0:
        centres = np.asarray(poses_from_params(jnp.asarray(cand, jnp.float32), reach.pivot).translation, np.float64)
        near = np.zeros((Vp.shape[0],) * 2, bool)
        near[: len(cand), : len(cand)] = np.linalg.norm(centres[:, None] - centres[None], axis=-1) < separation
        near = jnp.asarray(near)
    idx = greedy_selection(Vp, w, prior, n_pick, objective, spread_weight, prior_views, Fp, prior_framed, valid,
                           near)
    if objective == "coverage":
        idx = exchange_improve(Vp, Fp, w, prior, prior_framed, idx, valid,
                               jnp.float32(floor + MEAN_FLOOR_MARGIN if math.isfinite(floor) else -1.0), near)
    idx = np.asarray(idx)
    q_greedy = cand[idx]
    if n_pick < samples:  # fewer candidates than samples: repeat the best ones
        q_greedy = np.concatenate([q_greedy, q_greedy[: samples - n_pick]])
    greedy_score = score(q_greedy, floor)
    done("greedy")

    q_refined, refined_score = None, None
    if refine and field is not None:
        q_refined = _refine(q_greedy, field, tp, intr, reach, prior, prior_framed, objective, spread_weight,
                            refine_steps, floor + MEAN_FLOOR_MARGIN if math.isfinite(floor) else -1.0)
        # Projection: a refined pose outside the feasible grid's interior, or infeasible, keeps its greedy value.
        inside = np.asarray(reach.sd_at(jnp.asarray(q_refined, jnp.float32))) >= 0.0
        q_refined = np.where(inside[:, None], q_refined, q_greedy)
        moved = np.flatnonzero(np.any(np.abs(q_refined - q_greedy) > 1e-9, axis=1))
        if moved.size:
            ok = reach.feasible(q_refined[moved])
            q_refined[moved[~ok]] = q_greedy[moved[~ok]]
        refined_score = score(q_refined, floor)
    done("refine")

    # The start is scored with the floor too (it costs the start nothing when the floor is its own).
    options = [("start", ref_params[start_name], score(ref_params[start_name], floor)),
               ("greedy", q_greedy, greedy_score)]
    if q_refined is not None:
        options.append(("refined", q_refined, refined_score))
    kept, q_best, best = max(options, key=lambda o: o[2]["objective_value"])

    order = order_path(q_best, reach.pivot, reach.limits)
    q_best = q_best[order]
    seg = np.array([_pair_times(q_best[i : i + 2], reach.pivot, reach.limits)[0, 1] for i in range(samples - 1)])
    min_duration = float(seg.sum())
    if duration is None:
        duration = min_duration
    elif duration < min_duration * (1 - 1e-9):
        raise PlanError(f"the plan's {samples} poses need at least {min_duration:.2f} s under the speed and "
                        f"acceleration limits; duration {duration:.2f} s is too short")
    times = np.concatenate([[0.0], np.cumsum(seg)]) * (duration / min_duration if min_duration > 0 else 1.0)
    T_start_camera = poses_from_params(jnp.asarray(q_best, jnp.float32), reach.pivot)
    motion = Motion("plan", jnp.asarray(times, jnp.float32), T_start_camera,
                    jnp.asarray(np.asarray(T_start_camera.translation)[:, :2], jnp.float32))
    joints, names, feasible, robot_min, T_world_camera = None, (), reach.feasible(q_best), None, None
    if reach.robot is not None:
        mp = reach.robot.check_motion(motion)
        joints, names, feasible = mp.joints, tuple(reach.robot.joint_names), mp.feasible
        robot_min, T_world_camera = float(mp.min_duration), mp.ik.T_world_camera
    done("path")
    if bar is not None:
        bar.close()
    stages_out = {"greedy": greedy_score["objective_value"], "kept": kept,
                  "refined": None if refined_score is None else refined_score["objective_value"],
                  "start": references[start_name]["objective_value"], "candidates": int(cand.shape[0]),
                  "mean_floor": floor if math.isfinite(floor) else None, "min_separation_m": separation}
    return Plan(motion, q_best, objective, best, references, {"name": start_name, **references[start_name]},
                stages_out, float(duration), min_duration, joints, names, np.asarray(feasible, bool), robot_min,
                T_world_camera, prior_views, timings, source, reach.name)


# ------------------------------------------------------------------------------------------ adaptive mode


def _recording_task(rec, reach: ReachModel, *, grid, focal_distance: float, occluder_distance, blur: float,
                    crop: float):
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
    return tp, intr, V_of, soft, prior, prior_framed, len(rec), f"recording:{rec.source or ''} occluder {zo:.3f} m"


def estimate_occluder_distance(rec, focal_distance: float, *, depths: int = 16) -> float:
    """The depth (m, view frame of the middle camera) at which a recording's masks agree most: the plane
    where the largest fraction of the reprojected alpha is 0 in every covering view."""
    from .visibility import mask_occupancy

    zs = np.geomspace(0.15 * focal_distance, 0.9 * focal_distance, depths)
    scores = [float((mask_occupancy(rec, z, len(rec) // 2)[0] > 0.95).mean()) for z in zs]
    return float(zs[int(np.argmax(scores))])


def write_plan(p: Plan, path, *, force: bool = False) -> Path:
    """Write a plan's JSON atomically (refuses to overwrite without `force`)."""
    import json

    from .._io.files import atomic_path

    path = Path(path)
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(json.dumps(p.to_dict(), indent=1))
    return path


def plan_figure(p: Plan, path, *, force: bool = False) -> Path:
    """Draw a plan: the path in the motion plane (camera x, y) over the reference motions, and the measures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .._io.files import atomic_path

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4.2))
    xy = np.asarray(p.motion.T_start_camera.translation)[:, :2] * 100
    ax.plot(xy[:, 0], xy[:, 1], "-o", ms=3, color="C3", label=f"plan ({p.samples} poses)")
    ax.plot(xy[:1, 0], xy[:1, 1], "s", color="k", ms=6, label="start")
    for i, name in enumerate(p.references):
        a = p.references[name]["aperture_m"] * 100
        if name == "horizontal":
            ax.plot([-a / 2, a / 2], [0, 0], "--", color=f"C{i}", label=f"{name} ({a:.1f} cm)")
        elif name == "diagonal":
            d = a / 2 / math.sqrt(2)
            ax.plot([-d, d], [-d, d], "--", color=f"C{i}", label=f"{name} ({a:.1f} cm)")
        else:
            ax.plot([-a / 2, a / 2], [0, 0], ":", color=f"C{i}", lw=3, alpha=0.5, label=f"{name} chord ({a:.1f} cm)")
    ax.set_xlabel("camera x (cm)")
    ax.set_ylabel("camera y (cm, down)")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax.set_title(f"{p.source}: {p.objective} plan, {p.duration:.1f} s")
    names = ["plan", *p.references]
    seen = [p.predicted["seen_fraction"]] + [p.references[k]["seen_fraction"] for k in p.references]
    mean = [p.predicted["mean_visibility"]] + [p.references[k]["mean_visibility"] for k in p.references]
    x = np.arange(len(names))
    bx.bar(x - 0.2, [1 - s for s in seen], 0.4, label="unseen fraction")
    bx.bar(x + 0.2, mean, 0.4, label="mean visibility")
    bx.set_xticks(x, names)
    bx.legend(fontsize=8)
    bx.set_title("exact visibility of the target points")
    path = Path(path)
    with atomic_path(path, force=force) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    return path
