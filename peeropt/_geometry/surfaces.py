"""Focal surfaces: pytrees with named parameters that a ray can intersect.

Each surface has a static `frame`: "view" (the virtual camera's frame, OpenCV axes) or "world". A ray is
`origin + t * direction` in that frame; `intersect` returns the nearest `t > 0` on the surface and whether the
ray hits it there. Everything is jit-able, vmappable and differentiable in the parameters
(docs/conventions.md, "Focal surfaces").
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._errors import SurfaceError
from .cameras import matmul, rotation_xyz

__all__ = ["Surface", "Plane", "Sphere", "Cylinder", "HalfSphere", "surface_from_dict", "surface_to_dict",
           "register_surface_kind"]

_FRAMES = ("view", "world")
_EPS = 1e-9


def _dot(a, b):
    a, b = jnp.broadcast_arrays(a, b)  # explicit: the library runs under jax_numpy_rank_promotion="raise"
    return jnp.sum(a * b, axis=-1)


def _check_frame(frame: str) -> None:
    if frame not in _FRAMES:
        raise SurfaceError(f"surface frame must be one of {_FRAMES}, got '{frame}'")


def _solve_quadratic(a, b, c):
    """Roots t1 <= t2 of a t^2 + b t + c = 0 (a > 0) and whether they are real."""
    disc = b * b - 4.0 * a * c
    real = disc >= 0.0
    # Double where: sqrt's gradient is infinite at 0 and NaN below it.
    sq = jnp.sqrt(jnp.where(disc > 0.0, disc, 1.0))
    sq = jnp.where(disc > 0.0, sq, 0.0)
    a2 = 2.0 * jnp.where(a > _EPS, a, 1.0)
    return (-b - sq) / a2, (-b + sq) / a2, real & (a > _EPS)


def _first_positive(t1, t2, ok1, ok2):
    """The nearer of two candidate hits that lie in front (t > 0)."""
    use1 = ok1 & (t1 > 0.0)
    use2 = ok2 & (t2 > 0.0)
    t = jnp.where(use1, t1, jnp.where(use2, t2, 0.0))
    return t, use1 | use2


class Surface(eqx.Module):
    """Base class: a focal surface in the `frame` ("view" or "world")."""

    def intersect(
        self, origin: Float[ArrayLike, "... 3"], direction: Float[ArrayLike, "... 3"]
    ) -> tuple[Float[Array, ...], Bool[Array, ...]]:
        """Nearest t > 0 with `origin + t direction` on the surface, and whether there is one."""
        raise NotImplementedError

    def validate(self) -> None:
        """Raise SurfaceError for parameters that define no surface (host-side, on concrete values)."""
        for name, value in self.parameters().items():
            if not np.all(np.isfinite(np.asarray(value))):
                raise SurfaceError(f"{type(self).__name__}: parameter {name} = {value} is not finite")

    def to_dict(self) -> dict:
        """`surface_to_dict(self)`: {"kind", "frame", parameters...}, JSON-ready."""
        return surface_to_dict(self)

    @staticmethod
    def from_dict(d: dict) -> Surface:
        """`surface_from_dict(d)`: the surface of a `to_dict` description or a config table."""
        return surface_from_dict(d)

    def parameters(self) -> dict[str, np.ndarray]:
        """The named parameters as numpy values."""
        out = {}
        for f in self.__dataclass_fields__:
            if f == "frame":
                continue
            out[f] = np.asarray(getattr(self, f))
        return out


@jax.jit
def _plane_at_distance(distance, tilt_x, tilt_y):
    """(normal, offset) of `Plane.at_distance`, as one program (eagerly, each of its dozen operations compiled
    alone on a first call: 80-90 ms apiece on a GPU)."""
    n = matmul(rotation_xyz(tilt_x, tilt_y, 0.0), jnp.array([0.0, 0.0, 1.0], jnp.result_type(float)))
    n = n.astype(jnp.result_type(distance, jnp.float32))
    return n, jnp.asarray(distance, n.dtype) * n[2]


class Plane(Surface):
    """The plane `normal . X = offset` (the normal need not be unit length)."""

    normal: Float[ArrayLike, "*batch 3"]
    offset: Float[ArrayLike, "*batch"]
    frame: str = eqx.field(static=True, default="view")

    def __check_init__(self):
        _check_frame(self.frame)

    @staticmethod
    def at_distance(distance, tilt_x=0.0, tilt_y=0.0) -> Plane:
        """The view-frame plane through (0, 0, distance) with the view axis tilted by `tilt_x` about x, then
        `tilt_y` about y (radians), as its normal."""
        return Plane(*_plane_at_distance(distance, tilt_x, tilt_y), frame="view")

    @staticmethod
    def world_z(z) -> Plane:
        """The world plane Z = z."""
        z = jnp.asarray(z, jnp.result_type(z, jnp.float32))
        return Plane(jnp.array([0.0, 0.0, 1.0], z.dtype), z, frame="world")

    def intersect(self, origin, direction):
        nd = _dot(direction, self.normal)
        ok = jnp.abs(nd) > _EPS
        t = (self.offset - _dot(origin, self.normal)) / jnp.where(ok, nd, 1.0)
        return jnp.where(ok, t, 0.0), ok & (t > 0.0)

    def validate(self):
        super().validate()
        if np.linalg.norm(np.asarray(self.normal)) < 1e-12:
            raise SurfaceError("Plane: the normal is zero")


class Sphere(Surface):
    """The sphere |X - center| = radius."""

    center: Float[ArrayLike, "*batch 3"]
    radius: Float[ArrayLike, "*batch"]
    frame: str = eqx.field(static=True, default="view")

    def __check_init__(self):
        _check_frame(self.frame)

    def intersect(self, origin, direction):
        oc = origin - self.center
        t1, t2, real = _solve_quadratic(_dot(direction, direction), 2.0 * _dot(direction, oc),
                                        _dot(oc, oc) - self.radius**2)
        return _first_positive(t1, t2, real, real)

    def validate(self):
        super().validate()
        if float(self.radius) <= 0:
            raise SurfaceError(f"Sphere: radius must be positive, got {float(self.radius)}")


class Cylinder(Surface):
    """The infinite circular cylinder of `radius` around the line through `point` along `axis`."""

    point: Float[ArrayLike, "*batch 3"]
    axis: Float[ArrayLike, "*batch 3"]
    radius: Float[ArrayLike, "*batch"]
    frame: str = eqx.field(static=True, default="view")

    def __check_init__(self):
        _check_frame(self.frame)

    def intersect(self, origin, direction):
        a = self.axis / jnp.linalg.norm(self.axis)
        oc = origin - jnp.broadcast_to(self.point, jnp.shape(origin))
        d_perp = direction - _dot(direction, a)[..., None] * jnp.broadcast_to(a, jnp.shape(direction))
        oc_perp = oc - _dot(oc, a)[..., None] * jnp.broadcast_to(a, jnp.shape(oc))
        t1, t2, real = _solve_quadratic(_dot(d_perp, d_perp), 2.0 * _dot(d_perp, oc_perp),
                                        _dot(oc_perp, oc_perp) - self.radius**2)
        return _first_positive(t1, t2, real, real)

    def validate(self):
        super().validate()
        if float(self.radius) <= 0:
            raise SurfaceError(f"Cylinder: radius must be positive, got {float(self.radius)}")
        if np.linalg.norm(np.asarray(self.axis)) < 1e-12:
            raise SurfaceError("Cylinder: the axis is zero")


class HalfSphere(Surface):
    """The reference tool's parametric surface (view frame).

    The unit half-sphere |p| = 1, p_z <= 0 (a dome whose apex points at the camera), scaled by (sx, sy, sz),
    rotated by Rz(rz) Ry(ry) Rx(rx) about its centre, with its centre at (tx, ty, z + sz): unrotated, the apex
    lies at (tx, ty, z). Large sx, sy approximate the plane at depth z. Angles in radians.
    """

    sx: Float[ArrayLike, "*batch"]
    sy: Float[ArrayLike, "*batch"]
    sz: Float[ArrayLike, "*batch"]
    rx: Float[ArrayLike, "*batch"]
    ry: Float[ArrayLike, "*batch"]
    rz: Float[ArrayLike, "*batch"]
    tx: Float[ArrayLike, "*batch"]
    ty: Float[ArrayLike, "*batch"]
    z: Float[ArrayLike, "*batch"]
    frame: str = eqx.field(static=True, default="view")

    def __check_init__(self):
        _check_frame(self.frame)

    @staticmethod
    def create(z, *, sx=1.0, sy=1.0, sz=1.0, rx=0.0, ry=0.0, rz=0.0, tx=0.0, ty=0.0) -> HalfSphere:
        dt = jnp.result_type(z, jnp.float32)
        vals = [jnp.asarray(v, dt) for v in (sx, sy, sz, rx, ry, rz, tx, ty, z)]
        return HalfSphere(*vals)

    def intersect(self, origin, direction):
        R = rotation_xyz(self.rx, self.ry, self.rz)
        inv_s = 1.0 / jnp.stack([self.sx, self.sy, self.sz])
        c = jnp.stack([self.tx, self.ty, self.z + self.sz])
        # Into the unit sphere's frame: p = S^-1 R^T (X - c).
        o = matmul(origin - jnp.broadcast_to(c, jnp.shape(origin)), R)
        d = matmul(direction, R)
        o, d = o * jnp.broadcast_to(inv_s, o.shape), d * jnp.broadcast_to(inv_s, d.shape)
        t1, t2, real = _solve_quadratic(_dot(d, d), 2.0 * _dot(d, o), _dot(o, o) - 1.0)
        on_half1 = (o[..., 2] + t1 * d[..., 2]) <= 0.0
        on_half2 = (o[..., 2] + t2 * d[..., 2]) <= 0.0
        return _first_positive(t1, t2, real & on_half1, real & on_half2)

    def validate(self):
        super().validate()
        for k in ("sx", "sy", "sz"):
            if float(getattr(self, k)) <= 0:
                raise SurfaceError(f"HalfSphere: scale {k} must be positive, got {float(getattr(self, k))}")


_KINDS = {"plane": Plane, "sphere": Sphere, "cylinder": Cylinder, "half-sphere": HalfSphere}


def register_surface_kind(kind: str, cls: type) -> None:
    """Let `surface_to_dict` / `surface_from_dict` know a Surface subclass of another module by `kind`."""
    _KINDS[kind] = cls


def surface_to_dict(surface: Surface) -> dict:
    """A JSON/TOML-ready description: {"kind", "frame", parameters...} (lists of floats)."""
    kind = {v: k for k, v in _KINDS.items()}[type(surface)]
    out = {"kind": kind, "frame": surface.frame}
    for name, value in surface.parameters().items():
        v = np.asarray(value, np.float64)
        out[name] = v.tolist()
    return out


def surface_from_dict(d: dict) -> Surface:
    """Build a surface from `surface_to_dict` output or a config table.

    Besides the raw parameters, a plane may be given as {"kind": "plane", "distance": d, "tilt_x_deg": ..,
    "tilt_y_deg": ..} (view frame) or {"kind": "plane", "world_z": z}.
    """
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in _KINDS:
        raise SurfaceError(f"surface kind must be one of {sorted(_KINDS)}, got {kind!r}")
    frame = d.pop("frame", _KINDS[kind].__dataclass_fields__["frame"].default)
    if kind == "plane" and "distance" in d:
        p = Plane.at_distance(float(d.pop("distance")), math.radians(float(d.pop("tilt_x_deg", 0.0))),
                              math.radians(float(d.pop("tilt_y_deg", 0.0))))
        if frame != "view":
            raise SurfaceError("a plane given by 'distance' is in the view frame")
        surface = p
    elif kind == "plane" and "world_z" in d:
        surface = Plane.world_z(float(d.pop("world_z")))
        frame = "world"
    else:
        cls = _KINDS[kind]
        names = [f for f in cls.__dataclass_fields__ if f != "frame"]
        if kind == "half-sphere":
            for k, v in (("sx", 1.0), ("sy", 1.0), ("sz", 1.0), ("rx", 0.0), ("ry", 0.0), ("rz", 0.0),
                         ("tx", 0.0), ("ty", 0.0)):
                d.setdefault(k, v)
        missing = [n for n in names if n not in d]
        if missing:
            raise SurfaceError(f"{kind} surface needs parameters {missing}")
        vals = {n: jnp.asarray(d.pop(n), jnp.float32) for n in names}
        surface = cls(**vals, frame=frame)
    if d:
        raise SurfaceError(f"unknown {kind} surface parameters: {sorted(d)}")
    surface.validate()
    return surface


def is_concrete(tree) -> bool:
    """True when no leaf is being traced (so host-side checks can read values)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))
