"""Robot models for peering: config, forward kinematics, batched inverse kinematics and feasibility with MJX.

Convention: the robot's world frame is z up (gravity along -z), metres, radians. The base frame is x
forward, y left, z up. The camera frame is OpenCV (x right, y down, z forward); `T_world_camera` maps camera
coordinates to world coordinates. The feet stay at fixed footholds (a stance); a base pose is feasible when
inverse kinematics puts every foot within `foot_tolerance` of its foothold with every joint inside its limits
and the centre of mass projects inside the support polygon with `com_margin` to spare.

mujoco and mujoco.mjx are imported inside the functions that need them (mjx through `_mjx()`, which keeps its
optional-backend import messages out of the user's terminal), so `import peeropt` works without them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._errors import RobotConfigError
from .._geometry.cameras import Pose, rotation_xyz
from .._geometry.motions import Motion

__all__ = [
    "RobotConfig",
    "StanceConfig",
    "CameraMount",
    "LimitsConfig",
    "ReachConfig",
    "load_robot_config",
    "check_robot_model",
    "RobotConfigError",
    "Robot",
    "load_robot",
    "IKResult",
    "MotionPlan",
    "rest_to_rest_time",
    "REASON_FOOT",
    "REASON_JOINT",
    "REASON_BALANCE",
]

ASSETS = Path(__file__).resolve().parents[1] / "assets"  # peeropt/assets
IK_STEPS = 16  # LM iterations: feasible stance poses converge to < 1e-6 m in under 10
CHUNK = 1024  # poses per compiled IK call; every batch is padded to a multiple of this (one compilation)

# Lines mujoco.mjx prints at import when its optional Warp backend is not installed (peeropt never uses it).
_MJX_IMPORT_NOISE = ("Failed to import warp", "Failed to import mujoco_warp")


def _mjx():
    """`mujoco.mjx`, imported with the optional-backend messages it prints on stdout dropped (any other output of
    the import is passed on unchanged, and import errors propagate)."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            from mujoco import mjx
    finally:
        kept = [ln for ln in captured.getvalue().splitlines(keepends=True) if not ln.startswith(_MJX_IMPORT_NOISE)]
        sys.stdout.write("".join(kept))
    return mjx


# Bit flags of `IKResult.reasons`.
REASON_FOOT = 1
REASON_JOINT = 2
REASON_BALANCE = 4


# --------------------------------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class StanceConfig:
    base_position: tuple[float, float, float]  # nominal base origin in the world (m, z up)
    base_rpy_deg: tuple[float, float, float]  # nominal base roll, pitch, yaw (deg): R = Rz Ry Rx
    feet: tuple[str, ...]  # model sites at the foot contact points
    footholds: tuple[tuple[float, float, float], ...]  # world positions the feet stay at, one per foot
    joint_guess: dict  # joint name -> angle (rad): starting point of IK, on the intended knee branch


@dataclasses.dataclass(frozen=True)
class CameraMount:
    site: str  # model site whose frame is the OpenCV camera frame
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # extra mount translation in the site frame (m)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # extra mount rotation in the site frame (deg)


@dataclasses.dataclass(frozen=True)
class LimitsConfig:
    foot_tolerance: float = 1e-3  # m, largest foot-to-foothold distance of a feasible pose
    com_margin: float = 0.05  # m, distance the centre of mass must keep inside the support polygon
    joint_margin: float = 0.0  # rad kept clear of every joint limit
    joint_ranges_deg: dict = dataclasses.field(default_factory=dict)  # joint name -> [lo, hi] deg, overrides
    max_linear_speed: float = 0.3  # m/s of the base
    max_linear_accel: float = 1.0  # m/s^2 of the base
    max_angular_speed: float = 0.6  # rad/s of the base
    max_angular_accel: float = 2.0  # rad/s^2 of the base


@dataclasses.dataclass(frozen=True)
class ReachConfig:
    offset_range: tuple[float, float, float] = (0.25, 0.25, 0.25)  # +- m sampled in base x, y, z (world)
    rpy_range_deg: tuple[float, float, float] = (15.0, 15.0, 15.0)  # +- deg sampled in roll, pitch, yaw
    samples: int = 10000  # random candidate base poses
    seed: int = 0
    rays: int = 48  # directions of the boundary in a camera plane
    max_radius: float = 0.5  # m, longest ray tried
    pivot_distance: float = 0.4  # m, pivot of the axial-rotation reference motion behind the camera


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    name: str  # short robot name
    model: Path  # MJCF file
    base_body: str  # body carrying the floating base joint
    stance: StanceConfig
    camera: CameraMount
    limits: LimitsConfig
    reach: ReachConfig
    source: Path | None = None  # the TOML file it came from


def _tuple(x, n=None, name="value"):
    try:
        t = tuple(float(v) for v in x)
    except (TypeError, ValueError):
        raise RobotConfigError(f"{name} must be a list of numbers, got {x!r}") from None
    if n is not None and len(t) != n:
        raise RobotConfigError(f"{name} must have {n} numbers, got {len(t)}")
    if not all(math.isfinite(v) for v in t):
        raise RobotConfigError(f"{name} must hold finite numbers, got {list(t)}")
    return t


def _number(table: dict, key: str, where: str, *, low: float | None = None, strict: bool = True,
            integer: bool = False):
    """table[key] as a finite float (or int), > low (>= low unless `strict`); RobotConfigError naming
    `where.key`, the value and the range otherwise."""
    value = table[key]
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, int | float) or (integer and not isinstance(value, int)):
        raise RobotConfigError(f"{where}.{key} = {value!r}: expected {kind}")
    if not math.isfinite(value) or (low is not None and (value <= low if strict else value < low)):
        bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
        raise RobotConfigError(f"{where}.{key} = {value!r}: expected a finite {kind[2:]}{bound}")
    return int(value) if integer else float(value)


def _table(raw: dict, key: str) -> dict:
    if key not in raw:
        raise RobotConfigError(f"no [{key}] table")
    if not isinstance(raw[key], dict):
        raise RobotConfigError(f"{key} must be a table ([{key}]), got {raw[key]!r}")
    return raw[key]


def _known(table: dict, cls, where: str, extra=()) -> None:
    names = {f.name for f in dataclasses.fields(cls)} | set(extra)
    unknown = sorted(set(table) - names)
    if unknown:
        raise RobotConfigError(f"[{where}]: unknown keys {unknown} (known: {sorted(names)})")


def _read_toml(path: Path) -> dict:
    import tomllib

    if not path.is_file():
        raise RobotConfigError(f"{path}: robot config not found")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RobotConfigError(f"{path}: not a readable TOML robot config ({exc})") from exc


def _model_path(raw: dict, path: Path) -> Path:
    if "model" not in raw:
        raise RobotConfigError("no model key (the MJCF file, relative to the config or to peeropt/assets)")
    model = Path(str(raw["model"]))
    if not model.is_absolute():
        model = (path.parent / model) if (path.parent / model).exists() else ASSETS / model
    if not model.is_file():
        raise RobotConfigError(f"model {raw['model']!r} not found next to the config or in {ASSETS}")
    return model


def _stance(raw: dict) -> StanceConfig:
    st = _table(raw, "stance")
    _known(st, StanceConfig, "stance")
    for key in ("feet", "footholds", "base_position"):
        if key not in st:
            raise RobotConfigError(f"[stance] has no {key}")
    for key in ("feet", "footholds"):
        if not isinstance(st[key], list):
            raise RobotConfigError(f"stance.{key} must be a list, got {st[key]!r}")
    feet = tuple(str(f) for f in st["feet"])
    footholds = tuple(_tuple(p, 3, f"stance.footholds[{i}]") for i, p in enumerate(st["footholds"]))
    if len(footholds) != len(feet):
        raise RobotConfigError(f"stance: {len(feet)} feet but {len(footholds)} footholds (one foothold a foot)")
    if len(feet) < 3:
        raise RobotConfigError(f"stance.feet: a support polygon needs at least 3 feet, got {len(feet)}")
    guess = st.get("joint_guess", {})
    return StanceConfig(
        base_position=_tuple(st["base_position"], 3, "stance.base_position"),
        base_rpy_deg=_tuple(st.get("base_rpy_deg", (0, 0, 0)), 3, "stance.base_rpy_deg"),
        feet=feet,
        footholds=footholds,
        joint_guess={k: _number(guess, k, "stance.joint_guess") for k in guess},
    )


def _camera(raw: dict) -> CameraMount:
    cam = _table(raw, "camera")
    _known(cam, CameraMount, "camera")
    if "site" not in cam:
        raise RobotConfigError("[camera] has no site (the model site of the camera frame)")
    return CameraMount(
        site=str(cam["site"]),
        offset=_tuple(cam.get("offset", (0, 0, 0)), 3, "camera.offset"),
        rpy_deg=_tuple(cam.get("rpy_deg", (0, 0, 0)), 3, "camera.rpy_deg"),
    )


def _limits(raw: dict) -> LimitsConfig:
    lim = dict(raw.get("limits", {}))
    _known(lim, LimitsConfig, "limits")
    ranges = {}
    for k, v in lim.pop("joint_ranges_deg", {}).items():
        lo, hi = _tuple(v, 2, f"limits.joint_ranges_deg.{k}")
        if not lo < hi:
            raise RobotConfigError(f"limits.joint_ranges_deg.{k} = [{lo:g}, {hi:g}]: expected [lo, hi] with lo < hi "
                                   "(degrees)")
        ranges[k] = (lo, hi)
    positive = ("foot_tolerance", "max_linear_speed", "max_linear_accel", "max_angular_speed", "max_angular_accel")
    values = {k: _number(lim, k, "limits", low=0.0, strict=k in positive) if k in positive or k == "joint_margin"
              else _number(lim, k, "limits") for k in lim}
    return LimitsConfig(**values, joint_ranges_deg=ranges)


def _reach(raw: dict) -> ReachConfig:
    rc = dict(raw.get("reach", {}))
    _known(rc, ReachConfig, "reach")
    values = {}
    for key in ("offset_range", "rpy_range_deg"):
        if key in rc:
            values[key] = _tuple(rc[key], 3, f"reach.{key}")
            if min(values[key]) < 0:
                raise RobotConfigError(f"reach.{key} = {list(values[key])}: expected non-negative numbers")
    for key, low, strict in (("samples", 0, True), ("rays", 2, True), ("seed", 0, False)):
        if key in rc:
            values[key] = _number(rc, key, "reach", low=low, strict=strict, integer=True)
    for key in ("max_radius", "pivot_distance"):
        if key in rc:
            values[key] = _number(rc, key, "reach", low=0.0)
    return ReachConfig(**values)


def load_robot_config(path) -> RobotConfig:
    """Read a robot config TOML (configs/robots/*.toml), or one peeropt carries by its name ("anymal_like"). The
    model path is relative to the file, else to peeropt/assets/.

    Raises RobotConfigError (naming the file, the key, the value and the expected range) for a missing or
    malformed file, a missing table or key, unknown keys, feet and footholds of different counts, non-positive
    speed or acceleration limits, inverted joint ranges and the like. The model itself (its sites, bodies and
    joints) is checked by `check_robot_model`.
    """
    from .._io.resources import resolve_config

    path = resolve_config("robots", path)
    raw = _read_toml(path)
    try:
        if "name" not in raw:
            raise RobotConfigError("no name key (a short robot name)")
        return RobotConfig(
            name=str(raw["name"]),
            model=_model_path(raw, path),
            base_body=str(raw.get("base_body", "base")),
            stance=_stance(raw),
            camera=_camera(raw),
            limits=_limits(raw),
            reach=_reach(raw),
            source=path,
        )
    except RobotConfigError as exc:
        raise RobotConfigError(f"{path}: {exc}") from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise RobotConfigError(f"{path}: bad robot config ({type(exc).__name__}: {exc})") from exc


def check_robot_model(config: RobotConfig):
    """Load the MJCF model of `config` and check the names the config uses: the base body (with a free joint),
    the foot and camera sites and the joints of joint_ranges_deg / joint_guess. Returns the MjModel.

    Raises RobotConfigError naming the config and the model file (mujoco's own load error included for an
    unreadable or truncated model).
    """
    import mujoco

    where = f"{config.source or config.name}: model {config.model}"
    try:
        m = mujoco.MjModel.from_xml_path(str(config.model))
    except Exception as exc:  # noqa: BLE001 - mujoco raises ValueError (and others) for any bad model file
        raise RobotConfigError(f"{where}: mujoco cannot load it ({' '.join(str(exc).split())})") from exc

    def names(kind, count):
        return [mujoco.mj_id2name(m, kind, i) for i in range(count)]

    bodies, sites = names(mujoco.mjtObj.mjOBJ_BODY, m.nbody), names(mujoco.mjtObj.mjOBJ_SITE, m.nsite)
    joints = names(mujoco.mjtObj.mjOBJ_JOINT, m.njnt)
    if config.base_body not in bodies:
        raise RobotConfigError(f"{where}: base_body {config.base_body!r} is not a body of the model")
    for key, name in [*((f"stance.feet[{i}]", f) for i, f in enumerate(config.stance.feet)),
                      ("camera.site", config.camera.site)]:
        if name not in sites:
            raise RobotConfigError(f"{where}: {key} = {name!r} is not a site of the model (sites: "
                                   f"{[s for s in sites if s]})")
    for key, table in (("limits.joint_ranges_deg", config.limits.joint_ranges_deg),
                       ("stance.joint_guess", config.stance.joint_guess)):
        unknown = sorted(set(table) - set(joints))
        if unknown:
            raise RobotConfigError(f"{where}: {key} names joints not in the model: {unknown}")
    return m


# ----------------------------------------------------------------------------------------------- geometry


def rotation_to_quaternion(R: Float[Array, "*b 3 3"]) -> Float[Array, "*b 4"]:
    """(w, x, y, z) unit quaternion of a rotation matrix (Shepperd: pick the best-conditioned of 4 forms)."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    d = jnp.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], -1)
    k = jnp.argmax(d, -1)
    # Guard the square roots: each candidate is only used where its radicand is the largest (>= 1/4).
    s = [
        jnp.sqrt(jnp.maximum(1.0 + x, 1e-12)) * 2.0
        for x in (tr, 2 * d[..., 1] - tr, 2 * d[..., 2] - tr, 2 * d[..., 3] - tr)
    ]
    cand = [
        jnp.stack(
            [
                s[0] / 4,
                (R[..., 2, 1] - R[..., 1, 2]) / s[0],
                (R[..., 0, 2] - R[..., 2, 0]) / s[0],
                (R[..., 1, 0] - R[..., 0, 1]) / s[0],
            ],
            -1,
        ),
        jnp.stack(
            [
                (R[..., 2, 1] - R[..., 1, 2]) / s[1],
                s[1] / 4,
                (R[..., 0, 1] + R[..., 1, 0]) / s[1],
                (R[..., 0, 2] + R[..., 2, 0]) / s[1],
            ],
            -1,
        ),
        jnp.stack(
            [
                (R[..., 0, 2] - R[..., 2, 0]) / s[2],
                (R[..., 0, 1] + R[..., 1, 0]) / s[2],
                s[2] / 4,
                (R[..., 1, 2] + R[..., 2, 1]) / s[2],
            ],
            -1,
        ),
        jnp.stack(
            [
                (R[..., 1, 0] - R[..., 0, 1]) / s[3],
                (R[..., 0, 2] + R[..., 2, 0]) / s[3],
                (R[..., 1, 2] + R[..., 2, 1]) / s[3],
                s[3] / 4,
            ],
            -1,
        ),
    ]
    q = jnp.select([k[..., None] == i for i in range(4)], cand)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def _cross2(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise hull of (K, 2) points (monotone chain)."""
    p = sorted(map(tuple, np.asarray(points, np.float64)))
    if len(p) < 3:
        raise ValueError(f"a support polygon needs at least 3 footholds, got {len(p)}")

    def half(seq):
        out = []
        for q in seq:
            while len(out) >= 2 and _cross2(np.subtract(out[-1], out[-2]), np.subtract(q, out[-2])) <= 0:
                out.pop()
            out.append(q)
        return out[:-1]

    return np.array(half(p) + half(p[::-1]))


def polygon_margin(polygon: Float[Array, "k 2"], xy: Float[Array, "*b 2"]) -> Float[Array, " *b"]:
    """Signed distance (m) from xy to the nearest edge of a CCW convex polygon: positive inside."""
    a = polygon
    b = jnp.roll(polygon, -1, axis=0)
    e = b - a
    n = jnp.stack([-e[:, 1], e[:, 0]], -1) / jnp.linalg.norm(e, axis=-1, keepdims=True)  # inward normals
    return jnp.min(jnp.einsum("kj,...kj->...k", n, xy[..., None, :] - a), axis=-1)


# ---------------------------------------------------------------------------------------------- results


class IKResult(eqx.Module):
    """Inverse kinematics of a batch (B,) of base poses with the feet at their footholds (no B axis for the
    one pose that each step of a vmap solves).

    Attributes:
        joints: (B, J) solved joint angles (rad), in `Robot.joint_names` order.
        T_world_base: Pose (B,) requested base poses (world z up).
        T_world_camera: Pose (B,) camera poses at the solved joints (OpenCV camera axes).
        foot_error: (B, F) distance (m) of each foot from its foothold.
        joint_violation: (B, J) how far (rad) each joint is outside its limits (0 inside).
        com: (B, 3) centre of mass in the world.
        com_margin: (B,) signed distance (m) of the centre of mass from the support polygon edge (+ inside).
        feasible: (B,) every check passed.
        reasons: (B,) bit flags REASON_FOOT | REASON_JOINT | REASON_BALANCE of the failed checks.
    """

    joints: Float[Array, "*b j"]
    T_world_base: Pose
    T_world_camera: Pose
    foot_error: Float[Array, "*b f"]
    joint_violation: Float[Array, "*b j"]
    com: Float[Array, "*b 3"]
    com_margin: Float[Array, " *b"]
    feasible: Bool[Array, " *b"]
    reasons: Array

    def __getitem__(self, index) -> IKResult:
        return jax.tree_util.tree_map(lambda a: a[index], self)


@dataclasses.dataclass(frozen=True)
class MotionPlan:
    """A motion checked on a robot: joint trajectory, per-sample verdict and the base's speed needs."""

    motion: Motion
    ik: IKResult  # batched (N,) over the motion's samples
    feasible: np.ndarray  # (N,) bool, one verdict per sample
    reasons: list  # (N,) list of lists of strings (empty for a feasible sample)
    max_linear_speed: float  # m/s of the base, at the motion's own timing
    max_linear_accel: float  # m/s^2
    max_angular_speed: float  # rad/s
    max_angular_accel: float  # rad/s^2
    min_duration: float  # s, shortest uniform retiming of the samples within the base's limits
    min_duration_rest_to_rest: float  # s, bang-bang lower bound along the path, starting and ending at rest

    @property
    def joints(self) -> np.ndarray:
        return np.asarray(self.ik.joints)

    @property
    def all_feasible(self) -> bool:
        return bool(np.all(self.feasible))

    @property
    def within_limits(self) -> bool:
        return self.min_duration <= self.motion.duration * (1 + 1e-6)


# ------------------------------------------------------------------------------------------------- robot


class Robot:
    """A loaded robot: MuJoCo model on the host, its MJX copy, and jit-compiled kinematics.

    Build with `load_robot(config_or_path)`. `standing` is the IK solution of the nominal stance.
    """

    ik_chunk = CHUNK  # poses per compiled IK call (batches are padded to a multiple: one compilation)
    ik_steps = IK_STEPS  # Levenberg-Marquardt iterations per solve

    def __init__(self, config: RobotConfig):
        import mujoco

        m = mujoco.MjModel.from_xml_path(str(config.model))
        self.config = config
        self.mj_model = m
        ids = _model_indices(m, config)
        self._base_qpos, self.foot_ids, self.camera_id = ids.base_qpos, ids.foot_ids, ids.camera_id
        joints = _joint_tables(m, config, ids.foot_ids)
        self.joint_ids, self.joint_names, self._joint_qpos = joints.ids, joints.names, joints.qpos
        self._colours, self._colour_of, self._jac_mask = joints.colours, joints.colour_of, joints.jac_mask
        self.joint_lower, self.joint_upper, self._q_guess = joints.lower, joints.upper, joints.guess
        self.foot_names = tuple(config.stance.feet)
        self.footholds = np.asarray(config.stance.footholds, np.float64)
        self.support_polygon = _convex_hull(self.footholds[:, :2])
        self.total_mass = float(m.body_mass.sum())
        self._T_site_camera = _camera_mount(config.camera)
        self._mx, self._d0, self._qpos0 = _mjx_model(m)
        # Full float32 products inside MJX's kinematics too (accelerators default to TF32 for float32 matmuls).
        highest = jax.default_matmul_precision("highest")
        self._solve = jax.jit(highest(jax.vmap(self._solve_one, in_axes=(None, None, 0, 0))))
        self._fk = jax.jit(highest(jax.vmap(self._fk_one, in_axes=(None, None, 0, 0))))
        self.T_world_base_nominal = _nominal_base(config.stance)
        stand = self._solve_batch(_broadcast_pose(self.T_world_base_nominal, 1), self._q_guess)
        if not bool(stand.feasible[0]):
            raise ValueError(
                f"{config.source or config.name}: the nominal stance is infeasible: "
                + "; ".join(self.reasons(stand)[0])
            )
        self.standing = stand[0]
        self.q_standing = stand.joints[0]
        self.T_world_camera_nominal = stand.T_world_camera[0]
        # Rigid camera mount at the standing joints: base pose of a requested camera pose.
        self.T_camera_base = self.T_world_camera_nominal.inverse().compose(self.T_world_base_nominal)

    # ---- kinematics (traced) ----

    def _base_qpos_of(self, T_world_base: Pose):
        quat = rotation_to_quaternion(T_world_base.rotation)
        qpos = self._qpos0.at[self._base_qpos : self._base_qpos + 3].set(T_world_base.translation)
        return qpos.at[self._base_qpos + 3 : self._base_qpos + 7].set(quat)

    def _kin(self, mx, d0, qpos_base, q):
        return _mjx().kinematics(mx, d0.replace(qpos=qpos_base.at[self._joint_qpos].set(q)))

    def _fk_one(self, mx, d0, T_world_base: Pose, q):
        d = self._kin(mx, d0, self._base_qpos_of(T_world_base), q)
        T_world_site = Pose(d.site_xmat[self.camera_id], d.site_xpos[self.camera_id])
        com = jnp.einsum("b,bi->i", mx.body_mass, d.xipos) / self.total_mass
        return d.site_xpos[self.foot_ids], T_world_site.compose(self._T_site_camera), com

    def _solve_one(self, mx, d0, T_world_base: Pose, q0):
        footholds = jnp.asarray(self.footholds, jnp.float32)
        qpos_base = self._base_qpos_of(T_world_base)

        def residual(q):
            return (self._kin(mx, d0, qpos_base, q).site_xpos[self.foot_ids] - footholds).ravel()

        colours = jnp.asarray(self._colours)
        pick = jnp.asarray(self._colour_of)
        mask = jnp.asarray(self._jac_mask)
        nj = colours.shape[1]

        def body(carry, _):
            q, lam = carry
            r, cols = jax.vmap(lambda t: jax.jvp(residual, (q,), (t,)), out_axes=(None, 0))(colours)
            J = jnp.where(mask, cols[pick].T, 0.0)  # column k from the JVP of joint k's colour
            JtJ = J.T @ J
            dq = jnp.linalg.solve(JtJ + lam * (jnp.diag(jnp.diag(JtJ)) + 1e-6 * jnp.eye(nj)), -(J.T @ r))
            r_new = residual(q + dq)
            better = r_new @ r_new < r @ r
            return (jnp.where(better, q + dq, q), jnp.where(better, lam * 0.3, lam * 10.0)), None

        (q, _), _ = jax.lax.scan(body, (q0, jnp.float32(1e-3)), None, length=IK_STEPS)
        feet, T_world_camera, com = self._fk_one(mx, d0, T_world_base, q)
        lim = self.config.limits
        args = (self.footholds, self.joint_lower, self.joint_upper, self.support_polygon)
        checks = _checks(
            q, feet, com, *(jnp.asarray(a, jnp.float32) for a in args), lim.foot_tolerance, lim.com_margin
        )
        foot_error, violation, margin, feasible, reasons = checks
        return IKResult(
            q, T_world_base, T_world_camera, foot_error, violation, com, margin, feasible, reasons
        )

    # ---- public ----

    @property
    def n_joints(self) -> int:
        return len(self.joint_ids)

    def forward_kinematics(self, joints, T_world_base: Pose | None = None):
        """Feet (B, F, 3), `T_world_camera` Pose (B,) and centre of mass (B, 3) for joints (B, J).

        `T_world_base` (B,) defaults to the nominal stance base pose (world z up).
        """
        joints = jnp.atleast_2d(jnp.asarray(joints, jnp.float32))
        b = joints.shape[0]
        if T_world_base is None:
            T_world_base = _broadcast_pose(self.T_world_base_nominal, b)
        return self._fk(self._mx, self._d0, T_world_base, joints)

    def solve_ik(self, T_world_base: Pose, *, progress: bool = False) -> IKResult:
        """Joint angles putting every foot on its foothold for each base pose in a batch (B,) (world z up).

        Damped Gauss-Newton (Levenberg-Marquardt) on the foot position residuals of `mjx.kinematics`,
        `IK_STEPS` iterations from the stance guess, vmapped and jit-compiled once for `CHUNK` poses.
        """
        return self._solve_batch(T_world_base, self.q_standing, progress=progress)

    def _solve_batch(self, T_world_base: Pose, q_start, *, progress: bool = False) -> IKResult:
        """`solve_ik` from the joint angles `q_start` (J,) for every pose."""
        b = T_world_base.batch_shape[0]
        # Host arrays in, so every call hits the one compiled executable (committed device arrays would not).
        q0 = np.broadcast_to(np.asarray(q_start, np.float32), (CHUNK, self.n_joints))
        R_all = np.asarray(T_world_base.rotation, np.float32)
        t_all = np.asarray(T_world_base.translation, np.float32)
        outs = []
        starts = range(0, b, CHUNK)
        if progress:
            from tqdm import tqdm

            starts = tqdm(starts, desc="inverse kinematics", unit="chunk")
        for s in starts:
            n = min(CHUNK, b - s)
            chunk = Pose(_pad(R_all[s : s + n], CHUNK), _pad(t_all[s : s + n], CHUNK))
            out = self._solve(self._mx, self._d0, chunk, q0)
            outs.append(jax.tree_util.tree_map(lambda a: a[:n], out))
        return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *outs)

    def reasons(self, result: IKResult) -> list[list[str]]:
        """Why each pose of a batched result is infeasible: which foot, which joint, or balance."""
        lim = self.config.limits
        fe, jv = np.asarray(result.foot_error), np.asarray(result.joint_violation)
        q, margin = np.asarray(result.joints), np.asarray(result.com_margin)
        out = []
        for i in range(fe.shape[0]):
            why = []
            for f in np.flatnonzero(~(fe[i] <= lim.foot_tolerance)):
                why.append(
                    f"foot {self.foot_names[f]} is {1e3 * fe[i, f]:.1f} mm from its foothold "
                    f"(tolerance {1e3 * lim.foot_tolerance:g} mm)"
                )
            for j in np.flatnonzero(jv[i] > 0):
                why.append(
                    f"joint {self.joint_names[j]} at {q[i, j]:.3f} rad is outside "
                    f"[{self.joint_lower[j]:.3f}, {self.joint_upper[j]:.3f}]"
                )
            if not margin[i] >= lim.com_margin:
                why.append(
                    f"balance: centre of mass {100 * margin[i]:.1f} cm inside the support polygon "
                    f"(needs {100 * lim.com_margin:g} cm)"
                )
            out.append(why)
        return out

    def base_poses(self, offsets) -> Pose:
        """Base poses (B,) from offsets (B, 6) = (dx, dy, dz, roll, pitch, yaw) about the nominal stance.

        The translation is added in the world frame (z up); the rotation Rz(yaw) Ry(pitch) Rx(roll) turns
        the nominal base about its own origin.
        """
        off = jnp.asarray(offsets, jnp.float32)
        R = jax.vmap(rotation_xyz)(off[:, 3], off[:, 4], off[:, 5])
        T0 = self.T_world_base_nominal
        return Pose(jnp.einsum("bij,jk->bik", R, T0.rotation), T0.translation[None, :] + off[:, :3])

    def base_poses_for_camera(self, T_world_camera: Pose) -> Pose:
        """Base poses (B,) that put the rigidly mounted camera at `T_world_camera` (B,)."""
        return T_world_camera.compose(_broadcast_pose(self.T_camera_base, T_world_camera.batch_shape[0]))

    def check_motion(self, motion: Motion, T_world_start: Pose | None = None) -> MotionPlan:
        """Joint trajectory, per-sample verdict and speed needs of a camera motion.

        The motion's centre pose is `T_world_start` (default: the nominal standing camera pose). Unreachable
        samples are reported in `feasible` / `reasons`, never clipped.
        """
        if T_world_start is None:
            T_world_start = self.T_world_camera_nominal
        T_world_camera = motion.in_world(T_world_start)
        T_world_base = self.base_poses_for_camera(T_world_camera)
        ik = self.solve_ik(T_world_base)
        speeds = base_speeds(T_world_base, motion.times)
        lim = self.config.limits
        return MotionPlan(
            motion=motion,
            ik=ik,
            feasible=np.asarray(ik.feasible),
            reasons=self.reasons(ik),
            **speeds,
            **min_durations(T_world_base, motion.times, lim),
        )


def _checks(q, feet, com, footholds, lower, upper, polygon, foot_tolerance, com_margin):
    """Feasibility of one pose (traced): foot errors, joint violations, balance margin, verdict, flags."""
    foot_error = jnp.linalg.norm(feet - footholds, axis=-1)
    violation = jnp.maximum(jnp.maximum(lower - q, q - upper), 0.0)
    margin = polygon_margin(polygon, com[:2])
    bad_foot = jnp.any(~(foot_error <= foot_tolerance))  # NaN counts as a failure
    bad_joint = jnp.any(violation > 0) | jnp.any(~jnp.isfinite(q))
    bad_balance = ~(margin >= com_margin)
    reasons = bad_foot * REASON_FOOT + bad_joint * REASON_JOINT + bad_balance * REASON_BALANCE
    return foot_error, violation, margin, reasons == 0, reasons.astype(jnp.int32)


def _broadcast_pose(T: Pose, b: int) -> Pose:
    return Pose(jnp.broadcast_to(T.rotation, (b, 3, 3)), jnp.broadcast_to(T.translation, (b, 3)))


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    return (
        np.concatenate([a, np.broadcast_to(a[-1:], (n - a.shape[0],) + a.shape[1:])]) if a.shape[0] < n else a
    )


# ------------------------------------------------------------------------------------------ robot parts


@dataclasses.dataclass(frozen=True)
class _ModelIndices:
    base_qpos: int  # qpos address of the base's free joint
    foot_ids: np.ndarray  # (F,) site ids of the feet
    camera_id: int  # site id of the camera


def _model_indices(m, config: RobotConfig) -> _ModelIndices:
    """The base joint's qpos address and the foot and camera site ids of a MuJoCo model, by the config's names."""
    import mujoco

    def ident(kind, name):
        i = mujoco.mj_name2id(m, kind, name)
        if i < 0:
            raise ValueError(f"{config.model}: no {kind.name[6:].lower()} named {name!r}")
        return i

    base = ident(mujoco.mjtObj.mjOBJ_BODY, config.base_body)
    free = [
        j
        for j in range(m.njnt)
        if m.jnt_bodyid[j] == base and int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)
    ]
    if not free:
        raise ValueError(f"{config.model}: body {config.base_body!r} has no free joint")
    return _ModelIndices(
        base_qpos=int(m.jnt_qposadr[free[0]]),
        foot_ids=np.array([ident(mujoco.mjtObj.mjOBJ_SITE, s) for s in config.stance.feet]),
        camera_id=ident(mujoco.mjtObj.mjOBJ_SITE, config.camera.site),
    )


def _feet_moved(m, foot_ids) -> dict[int, list[int]]:
    """1-dof (hinge or slide) joint id -> indices of the feet it moves (empty: it moves none)."""
    import mujoco

    def ancestors(b):
        out = []
        while b > 0:
            out.append(b)
            b = int(m.body_parentid[b])
        return out

    foot_chain = [set(ancestors(int(m.site_bodyid[s]))) for s in foot_ids]
    hinge_like = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    joints = [j for j in range(m.njnt) if int(m.jnt_type[j]) in hinge_like]
    return {j: [f for f, ch in enumerate(foot_chain) if int(m.jnt_bodyid[j]) in ch] for j in joints}


def _jacobian_colouring(joint_ids, moves: dict, n_feet: int):
    """Greedy colouring: joints that move disjoint sets of feet share one Jacobian column evaluation.

    Returns colours (K, J) one-hot rows, colour_of (J,) and the Jacobian's sparsity mask (3F, J)."""
    groups: list[list[int]] = []
    for k, j in enumerate(joint_ids):
        for c in groups:
            if not any(set(moves[j]) & set(moves[joint_ids[i]]) for i in c):
                c.append(k)
                break
        else:
            groups.append([k])
    nj = len(joint_ids)
    colours = np.zeros((len(groups), nj), np.float32)
    colour_of = np.zeros(nj, np.int64)
    for ci, c in enumerate(groups):
        colours[ci, c] = 1.0
        colour_of[c] = ci
    mask = np.zeros((n_feet, nj), bool)
    for k, j in enumerate(joint_ids):
        mask[moves[j], k] = True
    return colours, colour_of, np.repeat(mask, 3, axis=0)


def _joint_ranges(m, joint_ids, names: tuple, limits: LimitsConfig) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) rad of each joint: the model's range (unlimited: +-inf), or the config's override."""
    lo, hi = m.jnt_range[joint_ids].T.astype(np.float64)
    limited = m.jnt_limited[joint_ids].astype(bool) if hasattr(m, "jnt_limited") else np.ones(len(joint_ids), bool)
    lo, hi = np.where(limited, lo, -np.inf), np.where(limited, hi, np.inf)
    for name, (a, b) in limits.joint_ranges_deg.items():
        if name not in names:
            raise ValueError(f"limits.joint_ranges_deg: {name!r} is not one of {names}")
        k = names.index(name)
        lo[k], hi[k] = math.radians(a), math.radians(b)
    return lo, hi


def _joint_guess(stance: StanceConfig, names: tuple, lo: np.ndarray, hi: np.ndarray) -> jax.Array:
    """IK's starting joints (J,): the stance's guess, else mid-range (0 for an unlimited joint)."""
    unknown = set(stance.joint_guess) - set(names)
    if unknown:
        raise ValueError(f"stance.joint_guess names unknown joints {sorted(unknown)}")
    guess = [stance.joint_guess.get(n, 0.5 * (a + b) if np.isfinite(a + b) else 0.0) for n, a, b in zip(names, lo, hi)]
    return jnp.asarray(np.array(guess), jnp.float32)


@dataclasses.dataclass(frozen=True)
class _JointTables:
    ids: np.ndarray  # (J,) IK joints: the 1-dof joints that move at least one foot
    names: tuple
    qpos: np.ndarray  # (J,) their qpos addresses
    colours: np.ndarray  # (K, J) Jacobian colouring (`_jacobian_colouring`)
    colour_of: np.ndarray  # (J,)
    jac_mask: np.ndarray  # (3F, J)
    lower: np.ndarray  # (J,) rad, with the config's margin
    upper: np.ndarray
    guess: jax.Array  # (J,) IK starting point


def _joint_tables(m, config: RobotConfig, foot_ids) -> _JointTables:
    """The IK joints of a model and their tables (ids, names, qpos, colouring, limits, starting guess)."""
    import mujoco

    moves = _feet_moved(m, foot_ids)
    ids = np.array([j for j in moves if moves[j]])
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, int(j)) for j in ids)
    colours, colour_of, jac_mask = _jacobian_colouring(ids, moves, len(foot_ids))
    lo, hi = _joint_ranges(m, ids, names, config.limits)
    margin = config.limits.joint_margin
    return _JointTables(ids, names, m.jnt_qposadr[ids].astype(np.int64), colours, colour_of, jac_mask,
                        lo + margin, hi - margin, _joint_guess(config.stance, names, lo, hi))


def _camera_mount(camera: CameraMount) -> Pose:
    """`T_site_camera`: the mount's extra rotation and offset in the camera site's frame."""
    return Pose(
        jnp.asarray(rotation_xyz(*np.radians(camera.rpy_deg)), jnp.float32),
        jnp.asarray(camera.offset, jnp.float32),
    )


def _nominal_base(stance: StanceConfig) -> Pose:
    """`T_world_base` of the nominal stance (world z up)."""
    return Pose(
        jnp.asarray(rotation_xyz(*np.radians(stance.base_rpy_deg)), jnp.float32),
        jnp.asarray(stance.base_position, jnp.float32),
    )


def _mjx_model(m):
    """(MJX model, its blank data, qpos0 (nq,)) of a MuJoCo model: what the compiled kinematics run on."""
    mjx = _mjx()
    mx = mjx.put_model(m)
    return mx, mjx.make_data(mx), jnp.asarray(m.qpos0, jnp.float32)


# ------------------------------------------------------------------------------------------------ speeds


def _rotation_angles(T: Pose) -> np.ndarray:
    """Angles (N-1,) of the relative rotations between consecutive poses."""
    R = np.asarray(T.rotation, np.float64)
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])
    c = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.arccos(c)


def _rotvecs(T: Pose) -> np.ndarray:
    """Rotation vectors (N, 3) of each pose relative to the first (fine for the small turns of peering)."""
    R = np.asarray(T.rotation, np.float64)
    rel = np.einsum("ji,njk->nik", R[0], R)
    angle = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
    axis = np.stack(
        [rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1
    )
    scale = np.where(angle > 1e-9, angle / np.maximum(2 * np.sin(angle), 1e-12), 0.5)
    return axis * scale[:, None]


def base_speeds(T_world_base: Pose, times) -> dict:
    """Largest base linear/angular speed and acceleration (finite differences) over a sampled motion."""
    t = np.asarray(times, np.float64)
    if t.size < 2:
        return dict(max_linear_speed=0.0, max_linear_accel=0.0, max_angular_speed=0.0, max_angular_accel=0.0)
    p = np.asarray(T_world_base.translation, np.float64)
    w = _rotvecs(T_world_base)
    out = {}
    for key, x in (("linear", p), ("angular", w)):
        v = np.gradient(x, t, axis=0)
        a = np.gradient(v, t, axis=0) if t.size >= 3 else np.zeros_like(v)
        # One-sided differences at the ends would read the start/stop of a sweep as an acceleration spike.
        inner = slice(1, -1) if t.size >= 5 else slice(None)
        out[f"max_{key}_speed"] = float(np.linalg.norm(v, axis=-1).max())
        out[f"max_{key}_accel"] = float(np.linalg.norm(a[inner], axis=-1).max())
    return out


def rest_to_rest_time(distance, v_max: float, a_max: float):
    """Shortest rest-to-rest time (s) over `distance` (m or rad; a number or an array, elementwise) with speed
    <= v_max and acceleration <= a_max (bang-bang, with a cruise phase where the distance allows one);
    0 for distances <= 0. Returns a float for a number, else an array of float64."""
    d = np.asarray(distance, np.float64)
    short = d <= v_max**2 / a_max
    t = np.where(short, 2.0 * np.sqrt(np.maximum(d, 0.0) / a_max), d / v_max + v_max / a_max)
    return float(t) if t.ndim == 0 else t


def min_durations(T_world_base: Pose, times, limits: LimitsConfig) -> dict:
    """Shortest uniform retiming of a motion within the base limits, and a rest-to-rest lower bound.

    Scaling time by s divides speeds by s and accelerations by s^2, so the uniform bound is
    T * max(v / v_max, sqrt(a / a_max)) over the linear and angular parts.
    """
    t = np.asarray(times, np.float64)
    duration = float(t[-1] - t[0]) if t.size > 1 else 0.0
    s = base_speeds(T_world_base, t)
    scale = max(
        s["max_linear_speed"] / limits.max_linear_speed,
        math.sqrt(s["max_linear_accel"] / limits.max_linear_accel),
        s["max_angular_speed"] / limits.max_angular_speed,
        math.sqrt(s["max_angular_accel"] / limits.max_angular_accel),
    )
    p = np.asarray(T_world_base.translation, np.float64)
    length = float(np.linalg.norm(np.diff(p, axis=0), axis=-1).sum()) if t.size > 1 else 0.0
    turn = float(_rotation_angles(T_world_base).sum()) if t.size > 1 else 0.0
    rest = max(
        rest_to_rest_time(length, limits.max_linear_speed, limits.max_linear_accel),
        rest_to_rest_time(turn, limits.max_angular_speed, limits.max_angular_accel),
    )
    return dict(min_duration=duration * scale, min_duration_rest_to_rest=rest)


@functools.lru_cache(maxsize=8)
def _load_cached(path: str) -> Robot:
    return _build_robot(load_robot_config(path))


def _build_robot(config: RobotConfig) -> Robot:
    """Robot(config) after `check_robot_model`; a ValueError of the model's own checks (an infeasible nominal
    stance, say) is reraised as RobotConfigError naming the config."""
    check_robot_model(config)
    try:
        return Robot(config)
    except RobotConfigError:
        raise
    except ValueError as exc:
        raise RobotConfigError(f"{config.source or config.name}: {exc}") from exc


def load_robot(config) -> Robot:
    """A Robot from a config path (cached per resolved path: compiled once per process) or a RobotConfig.

    Raises RobotConfigError for a bad config (see `load_robot_config`) or model (see `check_robot_model`).
    """
    from .._io.resources import resolve_config

    if isinstance(config, RobotConfig):
        return _build_robot(config)
    return _load_cached(str(resolve_config("robots", config).resolve()))
