"""The reachable camera poses of a robot standing still, and a compact description for the motion planner.

Convention: camera offsets are poses `T_nominal_camera` relative to the nominal standing camera frame
(OpenCV: x right, y down, z forward; the robot's vertical is camera -y), written as 6 numbers
(x, y, z, tilt, pan, roll): translation in metres, then rotation `Rz(roll) Ry(pan) Rx(tilt)` in radians about
the camera's x (tilt), y (pan, about the vertical) and z (roll) axes. The robot's world frame is z up. The
camera's motion plane is its x-y plane (horizontal = camera x, vertical = camera y).

The description: a boundary in the motion plane (orientation and depth held at nominal), traced by searching
along rays from the centre (so the region is taken to be star-shaped about the nominal pose), limits on the
other axes (depth, tilt, pan, roll, each searched alone from the centre), the largest aperture of each
reference motion, and the feasible fraction of random 6-D base poses.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import weakref
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._errors import PeeroptError
from .._geometry.cameras import Pose, rotation_xyz
from .._geometry.motions import motion_by_name
from .._io.files import atomic_path

__all__ = [
    "AXES",
    "camera_offset_poses",
    "ReachSamples",
    "sample_reach",
    "ray_limits",
    "plane_boundary",
    "max_aperture",
    "motion_offsets",
    "describe_reach",
    "write_json",
    "inside_boundary",
    "largest_feasible",
    "PlanError",
    "REFERENCE_MOTIONS",
    "poses_from_params",
    "reference_params",
    "PlanarReach",
    "ReachModel",
    "reach_model",
]

AXES = ("x", "y", "z", "tilt", "pan", "roll")
RAY_STEPS = 32  # radii per ray and pass; two passes resolve max_radius / 32^2 (0.5 mm for 0.5 m)
APERTURE_SAMPLES = 9  # samples of a reference motion when searching its largest aperture
# The reference motions a plan is compared with (and starts from), in the planner's order.
REFERENCE_MOTIONS = ("rotation", "horizontal", "diagonal")
FAMILY_STEPS = 24  # steps per pass of the pose family's aperture search (two passes: span / 24^2)


class PlanError(PeeroptError, ValueError):
    """A plan cannot be made as asked (no reachable candidate, a bad reach description, duration too short, bad
    options)."""


def camera_offset_poses(offsets) -> Pose:
    """`T_nominal_camera` (B,) from offsets (B, 6) = (x, y, z, tilt, pan, roll), see the module docstring."""
    off = jnp.asarray(offsets, jnp.float32)
    R = jax.vmap(rotation_xyz)(off[:, 3], off[:, 4], off[:, 5])
    return Pose(R, off[:, :3])


def _camera_offsets_of(T_nominal_camera: Pose) -> np.ndarray:
    """Inverse of `camera_offset_poses` for rotations within +-90 deg of pan."""
    R = np.asarray(T_nominal_camera.rotation, np.float64)
    pan = np.arcsin(np.clip(-R[:, 2, 0], -1, 1))
    tilt = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    roll = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.concatenate(
        [np.asarray(T_nominal_camera.translation, np.float64), np.stack([tilt, pan, roll], -1)], -1
    )


def _feasible_offsets(robot, offsets, progress=False):
    """IK of the base poses that put the camera at the given offsets from its nominal pose."""
    return _ik_of_camera_poses(robot, camera_offset_poses(offsets), progress)


def _ik_of_camera_poses(robot, T_nominal_camera: Pose, progress=False):
    """IK of the base poses that put the camera at `T_nominal_camera` (B,) from its nominal standing pose."""
    T_world_nominal = _broadcast(robot.T_world_camera_nominal, T_nominal_camera.batch_shape[0])
    T_world_base = robot.base_poses_for_camera(T_world_nominal.compose(T_nominal_camera))
    return robot.solve_ik(T_world_base, progress=progress)


def _broadcast(T: Pose, b: int) -> Pose:
    return Pose(jnp.broadcast_to(T.rotation, (b, 3, 3)), jnp.broadcast_to(T.translation, (b, 3)))


@dataclasses.dataclass(frozen=True)
class ReachSamples:
    """Random candidate base poses and the camera poses they give.

    base_offsets: (B, 6) (dx, dy, dz, roll, pitch, yaw) about the nominal base pose (world z up).
    camera_offsets: (B, 6) camera pose relative to its nominal pose, (x, y, z, tilt, pan, roll).
    feasible: (B,) bool; reasons: (B,) REASON_* bit flags.
    """

    base_offsets: np.ndarray
    camera_offsets: np.ndarray
    feasible: np.ndarray
    reasons: np.ndarray


def sample_reach(
    robot, samples: int | None = None, *, seed: int | None = None, progress=False
) -> ReachSamples:
    """Uniform random base poses within the config's `reach` ranges, solved and checked in one batch."""
    rc = robot.config.reach
    n = rc.samples if samples is None else int(samples)
    rng = np.random.default_rng(rc.seed if seed is None else seed)
    half = np.concatenate([rc.offset_range, np.radians(rc.rpy_range_deg)])
    base_offsets = rng.uniform(-half, half, size=(n, 6))
    ik = robot.solve_ik(robot.base_poses(base_offsets), progress=progress)
    T_nominal_camera = _broadcast(robot.T_world_camera_nominal.inverse(), n).compose(ik.T_world_camera)
    return ReachSamples(
        base_offsets, _camera_offsets_of(T_nominal_camera), np.asarray(ik.feasible), np.asarray(ik.reasons)
    )


def ray_limits(robot, directions, max_radius: float, *, progress=False) -> np.ndarray:
    """Feasible distance along each ray from the nominal camera pose.

    `directions` (K, 6) are unit steps in camera offsets (x, y, z, tilt, pan, roll); the result (K,) is the
    largest r <= max_radius such that every offset r' * d with r' <= r (on a grid of RAY_STEPS^2 points) is
    feasible. Two passes: a coarse grid, then a fine grid inside the first failing step.
    """
    d = np.asarray(directions, np.float64)
    lo = largest_feasible(
        lambda k, r: r * d[k][None],
        lambda rows: np.asarray(_feasible_offsets(robot, rows, progress).feasible),
        {k: max_radius for k in range(d.shape[0])},
    )
    return np.minimum(np.array([lo[k] for k in range(d.shape[0])]), max_radius)


def largest_feasible(rows_of, feasible, upper: dict, *, steps: int = RAY_STEPS, passes: int = 2) -> dict:
    """Largest parameter r of each key k (a ray, a reference motion) whose rows are all feasible on a grid.

    `rows_of(k, r)`: the (S, D) rows (poses) that parameter r of key k needs; `feasible(rows (M, D))`: (M,) bool,
    called once per pass with every key's grid in one batch; `upper`: key -> the search's upper bound. Each pass
    tries `steps` values from the last good one up to the next pass's step; the result (key -> r) resolves
    upper / steps^passes and may exceed `upper` by up to one fine step (callers clamp where that matters).
    """
    keys = list(upper)
    lo = {k: 0.0 for k in keys}
    step = {k: upper[k] / steps for k in keys}
    for _ in range(passes):
        blocks = [rows_of(k, lo[k] + step[k] * i) for k in keys for i in range(1, steps + 1)]
        ok = np.asarray(feasible(np.concatenate(blocks))).reshape(len(keys), steps, -1).all(-1)
        for j, k in enumerate(keys):
            first_bad = steps if ok[j].all() else int(np.argmin(ok[j]))
            lo[k] = lo[k] + step[k] * first_bad
            step[k] = step[k] / steps
    return {k: float(v) for k, v in lo.items()}


def plane_boundary(robot, axes=(0, 1), *, rays: int | None = None, max_radius: float | None = None):
    """Boundary (K, 2) of the reachable camera centres in the plane of two camera axes (default: x, y).

    The other offsets stay at nominal. Returns the vertices in order of ray angle (counter-clockwise from
    the first axis towards the second).
    """
    rc = robot.config.reach
    rays = rc.rays if rays is None else rays
    max_radius = rc.max_radius if max_radius is None else max_radius
    theta = 2 * np.pi * np.arange(rays) / rays
    dirs = np.zeros((rays, 6))
    dirs[:, axes[0]], dirs[:, axes[1]] = np.cos(theta), np.sin(theta)
    r = ray_limits(robot, dirs, max_radius)
    return np.stack([r * np.cos(theta), r * np.sin(theta)], -1)


def inside_boundary(boundary, points) -> np.ndarray:
    """Whether points (N, 2) lie inside the polygon `boundary` (K, 2) (even-odd rule)."""
    p = np.asarray(points, np.float64)
    a = np.asarray(boundary, np.float64)
    b = np.roll(a, -1, axis=0)
    x, y = p[:, None, 0], p[:, None, 1]
    crosses = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1]
        )
    return (np.sum(crosses & (x < xi), axis=1) % 2) == 1


def motion_offsets(name: str, aperture: float, samples: int, pivot_distance: float) -> np.ndarray:
    """Camera offsets (N, 6) (x, y, z, tilt, pan, roll) of a named reference motion (`motion_by_name`)."""
    kw = {"pivot_distance": pivot_distance} if name == "rotation" else {}
    m = motion_by_name(name, aperture, samples, **kw)
    return _camera_offsets_of(m.T_start_camera)


def max_aperture(robot, name: str, *, samples: int = APERTURE_SAMPLES, upper: float | None = None) -> float:
    """Largest aperture (m) of a reference motion ("horizontal", "vertical", "diagonal", "rotation") whose
    samples, centred on the nominal camera pose, are all feasible (resolution upper / RAY_STEPS^2)."""
    rc = robot.config.reach
    pivot = rc.pivot_distance
    upper = (2 * rc.max_radius if name != "rotation" else 2 * pivot) if upper is None else upper
    lo = largest_feasible(
        lambda k, a: motion_offsets(k, a, samples, pivot),
        lambda rows: np.asarray(_feasible_offsets(robot, rows).feasible),
        {name: upper},
    )
    return float(min(lo[name], upper))


def _round(x, digits=5):
    return np.round(np.asarray(x, np.float64), digits).tolist()


def _axis_limits(robot) -> dict:
    """Axis -> [lo, hi] of the depth (m) and the tilt, pan and roll (rad) offsets, each searched alone along
    +- its axis from the nominal pose (depth up to max_radius, angles up to 45 deg)."""
    rc = robot.config.reach
    dirs = np.zeros((8, 6))
    for i, ax in enumerate((2, 3, 4, 5)):
        dirs[2 * i, ax], dirs[2 * i + 1, ax] = 1.0, -1.0
    rmax = np.array([rc.max_radius] * 2 + [math.radians(45.0)] * 6)
    lim = np.concatenate(
        [ray_limits(robot, dirs[:2], rc.max_radius), ray_limits(robot, dirs[2:], math.radians(45))]
    )
    lim = np.minimum(lim, rmax)
    return {name: [-float(lim[2 * i + 1]), float(lim[2 * i])] for i, name in enumerate(("z", "tilt", "pan", "roll"))}


def _reference_entries(robot) -> dict:
    """Name -> {max_aperture, [pivot_distance], min_duration_at_90pct} of the four reference motions."""
    rc = robot.config.reach
    apertures = {}
    for name in ("horizontal", "vertical", "diagonal", "rotation"):
        a = max_aperture(robot, name)
        entry = {"max_aperture": a}
        if name == "rotation":
            entry["pivot_distance"] = rc.pivot_distance
        if a > 0:
            kw = {"pivot_distance": rc.pivot_distance} if name == "rotation" else {}
            plan = robot.check_motion(motion_by_name(name, 0.9 * a, 31, **kw))
            entry["min_duration_at_90pct"] = plan.min_duration_rest_to_rest
        apertures[name] = entry
    return apertures


def _boundary_entry(boundary: np.ndarray, axes: tuple[str, str]) -> dict:
    """A boundary (K, 2) with its extents (and, for the motion plane, its ranges)."""
    a, b = axes
    out = {"axes": list(axes), "boundary": _round(boundary),
           f"extent_{a}": float(np.ptp(boundary[:, 0])), f"extent_{b}": float(np.ptp(boundary[:, 1]))}
    if axes == ("x", "y"):
        out["x_range"] = [float(boundary[:, 0].min()), float(boundary[:, 0].max())]
        out["y_range"] = [float(boundary[:, 1].min()), float(boundary[:, 1].max())]
    return out


def _samples_entry(s: ReachSamples, cfg) -> dict:
    """Counts, reasons and the feasible camera offsets of the random 6-D base poses."""
    from .model import REASON_BALANCE, REASON_FOOT, REASON_JOINT

    feas = s.camera_offsets[s.feasible]
    counts = {
        k: int(np.sum((s.reasons & flag) != 0))
        for k, flag in (("foot", REASON_FOOT), ("joint", REASON_JOINT), ("balance", REASON_BALANCE))
    }
    return {
        "count": int(s.feasible.size),
        "feasible": int(s.feasible.sum()),
        "infeasible_by_reason": counts,
        "base_offset_half_range": list(cfg.reach.offset_range) + list(np.radians(cfg.reach.rpy_range_deg)),
        "feasible_camera_offsets_range": {
            ax: ([float(feas[:, i].min()), float(feas[:, i].max())] if len(feas) else None)
            for i, ax in enumerate(AXES)
        },
        "feasible_camera_offsets": _round(feas, 4),
    }


def describe_reach(
    robot, *, samples: int | None = None, seed: int | None = None, rays: int | None = None, progress=False
) -> dict:
    """The reach description as a JSON-ready dict (see the module docstring; lengths m, angles rad)."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=5, desc="reach", unit="step")  # motion plane, top view, axes, apertures, samples

    def tick(value):
        if bar is not None:
            bar.update(1)
        return value

    plane = tick(plane_boundary(robot, (0, 1), rays=rays))
    top = tick(plane_boundary(robot, (0, 2), rays=rays))
    axes = tick(_axis_limits(robot))
    references = tick(_reference_entries(robot))
    s = tick(sample_reach(robot, samples, seed=seed, progress=progress))
    if bar is not None:
        bar.close()
    cfg = robot.config
    return {
        "robot": cfg.name,
        "config": str(cfg.source) if cfg.source else None,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "convention": "camera offsets relative to the nominal standing camera (OpenCV: x right, y down, "
        "z forward); rotation Rz(roll) Ry(pan) Rx(tilt); metres and radians; robot world z up",
        "T_world_camera_nominal": _round(robot.T_world_camera_nominal.as_matrix()),
        "T_world_base_nominal": _round(robot.T_world_base_nominal.as_matrix()),
        "motion_plane": _boundary_entry(plane, ("x", "y")),
        "top_view": _boundary_entry(top, ("x", "z")),
        "axis_limits": axes,
        "reference_motions": references,
        "samples": _samples_entry(s, cfg),
        "limits": dataclasses.asdict(cfg.limits),
    }


def write_json(path, data: dict, *, force: bool = False) -> Path:
    """Write `data` as JSON atomically (temp file + rename); refuse to overwrite unless `force`
    (`OutputExistsError`, a FileExistsError)."""
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(json.dumps(data, indent=1) + "\n")
    return Path(path)


# ------------------------------------------------------------------------------------------ the pose family


@jax.jit
def poses_from_params(q: Float[ArrayLike, "b 3"], pivot: float | Float[ArrayLike, ""]) -> Pose:
    """`T_start_camera` (B,) of params q = (x, y, pan): turn by pan about the vertical axis through a pivot
    `pivot` m behind the camera, then shift by (x, y) in the turned camera's image plane. Jit-able."""
    q = jnp.asarray(q)
    x, y, a = q[:, 0], q[:, 1], q[:, 2]
    c, s = jnp.cos(a), jnp.sin(a)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    R = jnp.stack([jnp.stack([c, z, s], -1), jnp.stack([z, o, z], -1), jnp.stack([-s, z, c], -1)], -2)
    centre = jnp.stack([pivot * s + c * x, y, pivot * c - pivot - s * x], -1)
    return Pose(R, centre)


def reference_params(name: str, aperture: float, samples: int, pivot: float) -> np.ndarray:
    """Family params (N, 3) of a reference motion (REFERENCE_MOTIONS) at an aperture (m)."""
    s = np.linspace(-0.5, 0.5, samples) if samples > 1 else np.zeros(1)
    if name == "horizontal":
        return np.stack([aperture * s, 0 * s, 0 * s], 1)
    if name == "diagonal":
        r = aperture * s / math.sqrt(2.0)
        return np.stack([r, r, 0 * s], 1)
    if name == "rotation":
        theta = 2.0 * math.asin(min(1.0, aperture / (2 * pivot))) * s
        return np.stack([0 * s, 0 * s, theta], 1)
    raise PlanError(f"unknown reference motion {name!r}; expected one of {', '.join(REFERENCE_MOTIONS)}")


# ------------------------------------------------------------------------------------------ planar reach


_SPEED_LIMITS = ("max_linear_speed", "max_linear_accel", "max_angular_speed", "max_angular_accel")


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

    def to_dict(self) -> dict:
        """A reach description (the keys of `describe_reach` that a PlanarReach holds); JSON-ready."""
        return {
            "motion_plane": {"axes": ["x", "y"], "boundary": np.asarray(self.boundary, np.float64).tolist()},
            "axis_limits": {"pan": [-float(self.max_pan), float(self.max_pan)]},
            "reference_motions": {"rotation": {"pivot_distance": float(self.pivot_distance)}},
            "limits": {k: float(getattr(self, k)) for k in _SPEED_LIMITS},
        }

    @staticmethod
    def from_dict(d: dict, *, source: str = "reach description") -> PlanarReach:
        """From a reach description (`peeropt reach --out reach.json`, or `to_dict`): its motion-plane boundary,
        pan limits, rotation pivot and base speed limits (each limit missing: LimitsConfig's default)."""
        try:
            boundary = np.asarray(d["motion_plane"]["boundary"], np.float64)
            # `describe_reach` writes the pan range under axis_limits (radians); "axes" is an older spelling.
            axis_limits = d.get("axis_limits", d.get("axes", {}))
            pan = axis_limits.get("pan", [-math.radians(20), math.radians(20)])
            pivot = d.get("reference_motions", {}).get("rotation", {}).get("pivot_distance", 0.4)
            limits = {k: float(v) for k, v in d.get("limits", {}).items() if k in _SPEED_LIMITS}
        except (KeyError, TypeError, AttributeError, ValueError) as exc:
            raise PlanError(f"{source}: not a reach description ({exc})") from exc
        if boundary.ndim != 2 or boundary.shape[1] != 2 or boundary.shape[0] < 3:
            raise PlanError(f"{source}: motion_plane.boundary must be (K >= 3, 2), got shape {boundary.shape}")
        return PlanarReach(boundary, float(min(abs(pan[0]), abs(pan[1]))), float(pivot), **limits)

    @staticmethod
    def from_description(path_or_dict) -> PlanarReach:
        """`from_dict` of a reach description given as a dict or a JSON file path."""
        if isinstance(path_or_dict, dict):
            return PlanarReach.from_dict(path_or_dict)
        return PlanarReach.from_dict(json.loads(Path(path_or_dict).read_text()), source=str(path_or_dict))

    @staticmethod
    def disc(radius: float, **kw) -> PlanarReach:
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        return PlanarReach(np.stack([radius * np.cos(a), radius * np.sin(a)], 1), **kw)


# ------------------------------------------------------------------------------------------ the planner's reach


def _grid_points(span, grid) -> tuple[tuple, list, np.ndarray]:
    """(span, axes, points (G, 3)) of a (x, y, pan) grid of half-widths `span` and `grid` points per axis."""
    span = tuple(float(s) for s in span)
    axes = [np.linspace(-s, s, n) for s, n in zip(span, grid, strict=True)]
    return span, axes, np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


class ReachModel:
    """Feasibility of family params, the grid of feasible candidates, speed limits, and the robot (if any)."""

    def __init__(self, source, *, grid: tuple[int, int, int] = (21, 17, 7), span=(0.25, 0.2, 0.5)):
        self.source = source
        self.robot = None if isinstance(source, PlanarReach) else source
        if self.robot is not None:
            cfg = self.robot.config
            self.pivot = float(cfg.reach.pivot_distance)
            self.limits = tuple(getattr(cfg.limits, k) for k in _SPEED_LIMITS)
            self.name = cfg.name
        else:
            self.pivot = float(source.pivot_distance)
            self.limits = tuple(getattr(source, k) for k in _SPEED_LIMITS)
            self.name = "polygon"
            bx, by = np.abs(np.asarray(source.boundary)).max(0)
            span = (1.05 * bx, 1.05 * by, min(span[2], 1.05 * source.max_pan))
        self.span, self.axes, Q = _grid_points(span, grid)
        ok = self.feasible(Q).reshape(grid)
        if self.robot is not None and ok.any():
            # Fit the grid to the robot's reach: the feasible cells' extent plus one cell (where the true edge
            # may lie), so that the same number of grid points samples the reach more densely.
            step = np.array([2 * s / (n - 1) for s, n in zip(self.span, grid, strict=True)])
            self.span, self.axes, Q = _grid_points(np.abs(Q[ok.reshape(-1)]).max(0) + step, grid)
            ok = self.feasible(Q).reshape(grid)
        self.grid_feasible = ok
        self.candidates = Q[ok.reshape(-1)]
        if self.candidates.shape[0] == 0:
            raise PlanError(f"reach of {self.name}: no feasible pose on the candidate grid")
        from scipy.ndimage import distance_transform_edt

        # Signed distance (grid cells) to the feasible set's edge: the reach constraint of the refinement.
        self.signed_distance = (distance_transform_edt(ok) - distance_transform_edt(~ok)).astype(np.float32)
        self._apertures: dict = {}

    def feasible(self, q) -> np.ndarray:
        """(B,) whether each param row (x, y, pan) is a reachable camera pose."""
        q = np.asarray(q, np.float64).reshape(-1, 3)
        T_start_camera = poses_from_params(jnp.asarray(q, jnp.float32), self.pivot)
        if self.robot is None:
            xy = np.asarray(T_start_camera.translation)[:, :2]
            return inside_boundary(self.source.boundary, xy) & (np.abs(q[:, 2]) <= self.source.max_pan + 1e-9)
        return np.asarray(_ik_of_camera_poses(self.robot, T_start_camera).feasible)

    def sd_at(self, q):
        """Signed distance (grid cells, + inside) of params q (B, 3), trilinear on the grid. Jit-able."""
        return sd_at(jnp.asarray(self.signed_distance), jnp.asarray(self.span, jnp.float32), q)

    def reference_params(self, name: str, aperture: float, samples: int) -> np.ndarray:
        """Family params (N, 3) of a reference motion at an aperture."""
        return reference_params(name, aperture, samples, self.pivot)

    def max_apertures(self, samples: int = 9) -> dict[str, float]:
        """Largest aperture (m) of each reference motion with every sample reachable (`largest_feasible`: two
        passes of FAMILY_STEPS, all motions in one batch per pass)."""
        if samples not in self._apertures:
            upper = {"horizontal": 2 * self.span[0], "diagonal": 2 * math.hypot(self.span[0], self.span[1]),
                     "rotation": min(4 * self.pivot * math.sin(min(self.span[2], math.pi / 2 - 1e-3) / 2),
                                     2 * self.pivot)}
            self._apertures[samples] = largest_feasible(
                lambda k, a: self.reference_params(k, a, samples), self.feasible,
                {k: upper[k] for k in REFERENCE_MOTIONS}, steps=FAMILY_STEPS)
        return self._apertures[samples]


def sd_at(sd: Float[Array, "a b c"], span: Float[Array, " 3"], q: Float[Array, "n 3"]):
    """Trilinear value of a grid `sd` over (x, y, pan) half-widths `span` at params q (N, 3). Jit-able."""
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
        key = (robot.boundary.tobytes(), robot.max_pan, robot.pivot_distance,
               *(getattr(robot, k) for k in _SPEED_LIMITS))
        if key not in _POLY_CACHE:
            _POLY_CACHE[key] = ReachModel(robot)
        return _POLY_CACHE[key]
    if isinstance(robot, str | os.PathLike):
        if Path(robot).suffix.lower() == ".json":
            return reach_model(PlanarReach.from_description(robot))
        from .model import load_robot

        robot = load_robot(robot)
    if robot not in _REACH_CACHE:
        _REACH_CACHE[robot] = ReachModel(robot)
    return _REACH_CACHE[robot]
