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
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._geometry.cameras import Pose, rotation_xyz
from .._geometry.motions import motion_by_name

__all__ = [
    "AXES",
    "camera_offset_poses",
    "ReachSamples",
    "sample_reach",
    "ray_limits",
    "plane_boundary",
    "max_aperture",
    "describe_reach",
    "write_json",
    "reach_figure",
    "inside_boundary",
]

AXES = ("x", "y", "z", "tilt", "pan", "roll")
RAY_STEPS = 32  # radii per ray and pass; two passes resolve max_radius / 32^2 (0.5 mm for 0.5 m)
APERTURE_SAMPLES = 9  # samples of a reference motion when searching its largest aperture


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
    T_nominal_camera = camera_offset_poses(offsets)
    b = T_nominal_camera.batch_shape[0]
    T0 = robot.T_world_camera_nominal
    T_world_nominal = Pose(jnp.broadcast_to(T0.rotation, (b, 3, 3)), jnp.broadcast_to(T0.translation, (b, 3)))
    T_world_base = robot.base_poses_for_camera(T_world_nominal.compose(T_nominal_camera))
    return robot.solve_ik(T_world_base, progress=progress)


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
    T_nominal_camera = robot.T_world_camera_nominal.inverse()
    T_nominal_camera = Pose(
        jnp.broadcast_to(T_nominal_camera.rotation, (n, 3, 3)),
        jnp.broadcast_to(T_nominal_camera.translation, (n, 3)),
    ).compose(ik.T_world_camera)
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
    k = d.shape[0]
    lo = np.zeros(k)
    step = max_radius / RAY_STEPS
    for _ in range(2):
        r = lo[:, None] + step * np.arange(1, RAY_STEPS + 1)[None, :]  # (K, S)
        ok = np.asarray(
            _feasible_offsets(robot, (r[..., None] * d[:, None, :]).reshape(-1, 6), progress).feasible
        )
        ok = ok.reshape(k, RAY_STEPS)
        first_bad = np.where(ok.all(1), RAY_STEPS, np.argmin(ok, axis=1))
        lo = lo + step * first_bad
        step = step / RAY_STEPS
    return np.minimum(lo, max_radius)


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


def _motion_offsets(name: str, aperture: float, samples: int, pivot_distance: float) -> np.ndarray:
    kw = {"pivot_distance": pivot_distance} if name == "rotation" else {}
    m = motion_by_name(name, aperture, samples, **kw)
    return _camera_offsets_of(m.T_start_camera)


def max_aperture(robot, name: str, *, samples: int = APERTURE_SAMPLES, upper: float | None = None) -> float:
    """Largest aperture (m) of a reference motion ("horizontal", "vertical", "diagonal", "rotation") whose
    samples, centred on the nominal camera pose, are all feasible (resolution upper / RAY_STEPS^2)."""
    rc = robot.config.reach
    pivot = rc.pivot_distance
    upper = (2 * rc.max_radius if name != "rotation" else 2 * pivot) if upper is None else upper
    lo, step = 0.0, upper / RAY_STEPS
    for _ in range(2):
        apertures = lo + step * np.arange(1, RAY_STEPS + 1)
        offs = np.concatenate([_motion_offsets(name, a, samples, pivot) for a in apertures])
        ok = np.asarray(_feasible_offsets(robot, offs).feasible).reshape(RAY_STEPS, samples).all(1)
        first_bad = RAY_STEPS if ok.all() else int(np.argmin(ok))
        lo = lo + step * first_bad
        step = step / RAY_STEPS
    return float(min(lo, upper))


def _round(x, digits=5):
    return np.round(np.asarray(x, np.float64), digits).tolist()


def describe_reach(
    robot, *, samples: int | None = None, seed: int | None = None, rays: int | None = None, progress=False
) -> dict:
    """The reach description as a JSON-ready dict (see the module docstring; lengths m, angles rad)."""
    from .model import REASON_BALANCE, REASON_FOOT, REASON_JOINT

    rc = robot.config.reach
    steps = ["motion plane", "top view", "axes", "apertures", "samples"]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(steps), desc="reach", unit="step")

    def tick():
        if bar is not None:
            bar.update(1)

    plane = plane_boundary(robot, (0, 1), rays=rays)
    tick()
    top = plane_boundary(robot, (0, 2), rays=rays)
    tick()
    dirs = np.zeros((8, 6))
    for i, ax in enumerate((2, 3, 4, 5)):
        dirs[2 * i, ax], dirs[2 * i + 1, ax] = 1.0, -1.0
    rmax = np.array([rc.max_radius] * 2 + [math.radians(45.0)] * 6)
    lim = np.concatenate(
        [ray_limits(robot, dirs[:2], rc.max_radius), ray_limits(robot, dirs[2:], math.radians(45))]
    )
    lim = np.minimum(lim, rmax)
    axes = {
        name: [-float(lim[2 * i + 1]), float(lim[2 * i])]
        for i, name in enumerate(("z", "tilt", "pan", "roll"))
    }
    tick()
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
    tick()
    s = sample_reach(robot, samples, seed=seed, progress=progress)
    tick()
    if bar is not None:
        bar.close()
    feas = s.camera_offsets[s.feasible]
    counts = {
        k: int(np.sum((s.reasons & flag) != 0))
        for k, flag in (("foot", REASON_FOOT), ("joint", REASON_JOINT), ("balance", REASON_BALANCE))
    }
    cfg = robot.config
    return {
        "robot": cfg.name,
        "config": str(cfg.source) if cfg.source else None,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "convention": "camera offsets relative to the nominal standing camera (OpenCV: x right, y down, "
        "z forward); rotation Rz(roll) Ry(pan) Rx(tilt); metres and radians; robot world z up",
        "T_world_camera_nominal": _round(robot.T_world_camera_nominal.as_matrix()),
        "T_world_base_nominal": _round(robot.T_world_base_nominal.as_matrix()),
        "motion_plane": {
            "axes": ["x", "y"],
            "boundary": _round(plane),
            "extent_x": float(plane[:, 0].max() - plane[:, 0].min()),
            "extent_y": float(plane[:, 1].max() - plane[:, 1].min()),
            "x_range": [float(plane[:, 0].min()), float(plane[:, 0].max())],
            "y_range": [float(plane[:, 1].min()), float(plane[:, 1].max())],
        },
        "top_view": {
            "axes": ["x", "z"],
            "boundary": _round(top),
            "extent_x": float(top[:, 0].max() - top[:, 0].min()),
            "extent_z": float(top[:, 1].max() - top[:, 1].min()),
        },
        "axis_limits": axes,
        "reference_motions": apertures,
        "samples": {
            "count": int(s.feasible.size),
            "feasible": int(s.feasible.sum()),
            "infeasible_by_reason": counts,
            "base_offset_half_range": list(cfg.reach.offset_range)
            + list(np.radians(cfg.reach.rpy_range_deg)),
            "feasible_camera_offsets_range": {
                ax: ([float(feas[:, i].min()), float(feas[:, i].max())] if len(feas) else None)
                for i, ax in enumerate(AXES)
            },
            "feasible_camera_offsets": _round(feas, 4),
        },
        "limits": dataclasses.asdict(cfg.limits),
    }


def _atomic_write(path: Path, write, force: bool):
    """`write(tmp)` into a temporary beside `path` that then replaces it (see `atomic_path`: OutputExistsError, a
    FileExistsError, for an existing `path` without `force`)."""
    from .._io.files import atomic_path

    with atomic_path(path, force=force) as tmp:
        write(tmp)


def write_json(path, data: dict, *, force: bool = False) -> Path:
    """Write `data` as JSON atomically (temp file + rename); refuse to overwrite unless `force`."""

    def write(tmp):
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1)
            f.write("\n")

    _atomic_write(path, write, force)
    return Path(path)


def reach_figure(robot, description: dict, path, *, force: bool = False, plan_offsets=None,
                 plan_label: str = "optimised plan") -> Path:
    """Two panels: the motion plane (boundary, feasible random samples, the horizontal, vertical and diagonal
    shifts) and the top view (boundary in camera x-z with the axial-rotation arc), in centimetres.

    `plan_offsets` (N, 3): camera centres of a plan relative to the nominal camera (camera frame, metres), drawn in
    both panels in visiting order."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mp, top = description["motion_plane"], description["top_view"]
    refs = description["reference_motions"]
    pivot = robot.config.reach.pivot_distance
    feas = np.asarray(description["samples"]["feasible_camera_offsets"]).reshape(-1, 6)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 5))

    def closed(b):
        b = 100 * np.asarray(b)
        return np.concatenate([b, b[:1]])

    if len(feas):
        ax1.scatter(
            100 * feas[:, 0], -100 * feas[:, 1], s=2, c="0.75", label="feasible 6-D samples (projected)"
        )
    b = closed(mp["boundary"])
    ax1.plot(b[:, 0], -b[:, 1], "k-", lw=1.5, label="boundary (orientation, depth fixed)")
    colours = {"horizontal": "C0", "vertical": "C1", "diagonal": "C2", "rotation": "C3"}
    for name in ("horizontal", "vertical", "diagonal"):
        a = 0.9 * refs[name]["max_aperture"]
        off = _motion_offsets(name, a, 15, pivot)
        ax1.plot(
            100 * off[:, 0],
            -100 * off[:, 1],
            "o-",
            ms=3,
            color=colours[name],
            label=f"{name} shift, {100 * a:.1f} cm",
        )
    plan_xyz = None if plan_offsets is None else 100 * np.asarray(plan_offsets, np.float64).reshape(-1, 3)
    if plan_xyz is not None:
        ax1.plot(plan_xyz[:, 0], -plan_xyz[:, 1], "s-", ms=3, lw=0.8, color="C4",
                 label=f"{plan_label} ({len(plan_xyz)} poses)")
    ax1.set_xlabel("camera x (right) [cm]")
    ax1.set_ylabel("camera -y (up) [cm]")
    ax1.set_title(
        f"{robot.config.name}: motion plane  ({100 * mp['extent_x']:.1f} x {100 * mp['extent_y']:.1f} cm)"
    )
    ax1.set_aspect("equal")
    ax1.legend(fontsize=7, loc="lower left")
    ax1.grid(alpha=0.3)

    t = closed(top["boundary"])
    ax2.plot(t[:, 0], t[:, 1], "k-", lw=1.5, label="boundary (orientation, height fixed; the arc also turns)")
    a = 0.9 * refs["rotation"]["max_aperture"]
    m = motion_by_name("rotation", a, 15, pivot_distance=pivot)
    c = 100 * np.asarray(m.T_start_camera.translation)
    fwd = np.asarray(m.T_start_camera.rotation)[:, :, 2]
    ax2.plot(
        c[:, 0],
        c[:, 2],
        "o-",
        ms=3,
        color=colours["rotation"],
        label=f"axial rotation, chord {100 * a:.1f} cm",
    )
    ax2.quiver(c[:, 0], c[:, 2], fwd[:, 0], fwd[:, 2], color=colours["rotation"], scale=12, width=0.004)
    if plan_xyz is not None:
        ax2.plot(plan_xyz[:, 0], plan_xyz[:, 2], "s-", ms=3, lw=0.8, color="C4", label=plan_label)
    ax2.set_xlabel("camera x (right) [cm]")
    ax2.set_ylabel("camera z (forward) [cm]")
    ax2.set_title("top view: reach and the rotation arc (arrows: view direction)")
    ax2.set_aspect("equal")
    ax2.legend(fontsize=7, loc="lower left")
    ax2.grid(alpha=0.3)
    fig.tight_layout()

    def write(tmp):
        fig.savefig(tmp, dpi=120, format=Path(path).suffix.lstrip(".") or "png")

    try:
        _atomic_write(path, write, force)
    finally:
        plt.close(fig)
    return Path(path)
