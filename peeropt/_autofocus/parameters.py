"""The parameterisations the refinement searches: solver parameters y -> focal surface.

Inverse distance u (1 / m, along the view axis at the ROI centre) is searched inside a peak's bracket
`[lo, hi]`; bounded parameters are reparameterised (module docstring of `peeropt._autofocus.search`, step 4):

- "plane", "world-plane": y = t in [0, 1], u = lo + t (hi - lo).
- "tilted-plane": (t, tilt_x, tilt_y), u = lo + sigmoid(t)(hi - lo), tilt = max_tilt tanh(.).
- "cylinder": (t, log radius, axis angle), angle = (pi / 2) tanh(.) from the view's y axis.
- "half-sphere": (t, log sx, log sy, log sz).
- "dem": (t,), u = lo + sigmoid(t)(hi - lo): the height field `aux["dem"]` moved vertically so that its median
  height lies on the world plane Z = cz + g / u ("world-plane" at that u); only its offset is fitted.

`aux` holds the per-call constants: "ray" (3,) the view-frame ROI centre direction (z = 1), "g" and "cz" the
world-plane gain and the view's camera z, "r0" the radius / scale start (m), "max_tilt" (radians); for "dem"
also "dem" (the `HeightField`, offset 0) and "dem_level" (its median height), from `dem_aux`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import SurfaceError
from .._geometry.heightfield import HeightField
from .._geometry.surfaces import Cylinder, HalfSphere, Plane

__all__ = ["N_PARAMS", "EVALS_PER_STEP", "inverse_distance", "build_surface", "built_surface", "initial_starts",
           "dem_aux"]

# Number of parameters each kind refines.
N_PARAMS = {"plane": 1, "world-plane": 1, "tilted-plane": 3, "cylinder": 3, "half-sphere": 4, "dem": 1}
# Integrals a vmapped solver step computes per start: GoldenSearch evaluates one point; NelderMead evaluates
# the reflection and one of expansion / contraction, and under vmap its shrink branch (n + 1 vertices) runs as
# a select on every step.
EVALS_PER_STEP = {"plane": 1, "world-plane": 1, "tilted-plane": 6, "cylinder": 6, "half-sphere": 7, "dem": 4}


def _sigmoid_u(t, lo, hi):
    return lo + jax.nn.sigmoid(t) * (hi - lo)


def inverse_distance(kind: str, y, bracket):
    """The inverse distance u (1 / m, along the view axis at the ROI centre) that parameters `y` encode."""
    lo, hi = bracket[0], bracket[1]
    if kind in ("plane", "world-plane"):
        return lo + jnp.clip(y, 0.0, 1.0) * (hi - lo)
    return _sigmoid_u(y[0], lo, hi)


def build_surface(kind: str, y, bracket, aux, du=0.0):
    """The surface of parameters `y` for a start with inverse-distance bracket (lo, hi), its inverse distance
    shifted by `du` (the same shape moved along the view axis; used by the detrended score)."""
    ray, g, cz, r0, max_tilt = aux["ray"], aux["g"], aux["cz"], aux["r0"], aux["max_tilt"]
    # A shift past infinity (u <= 0) would put the surface behind the camera: clamp it (the detrended score
    # then falls back to its near side, see `peeropt._autofocus.scoring.detrend`).
    u = jnp.maximum(inverse_distance(kind, y, bracket) + du, 1e-6)
    if kind in ("plane", "world-plane"):
        if kind == "plane":
            return Plane.at_distance(1.0 / u)
        return Plane.world_z(cz + g / u)
    if kind == "dem":
        return aux["dem"].with_offset(cz + g / u - aux["dem_level"])
    d = 1.0 / u
    if kind == "tilted-plane":
        return Plane.at_distance(d, max_tilt * jnp.tanh(y[1]), max_tilt * jnp.tanh(y[2]))
    ray_unit = ray / jnp.linalg.norm(ray)
    front = ray * d  # the surface point on the ROI centre ray, at depth d
    if kind == "cylinder":
        r = r0 * jnp.exp(y[1])
        angle = 0.5 * math.pi * jnp.tanh(y[2])
        axis = jnp.stack([jnp.sin(angle), jnp.cos(angle), jnp.zeros_like(angle)])
        return Cylinder(front + r * ray_unit, axis, r)
    if kind == "half-sphere":
        sx, sy, sz = (r0 * jnp.exp(y[k]) for k in (1, 2, 3))
        return HalfSphere.create(front[2], sx=sx, sy=sy, sz=sz, tx=front[0], ty=front[1])
    raise SurfaceError(f"unknown surface kind {kind!r}")


def built_surface(kind: str, y, bracket, aux):
    """`build_surface` for concrete parameters, as one compiled program per kind (eagerly, each of its dozen
    operations compiled alone on a first call: 80-90 ms apiece on a GPU); fresh device arrays."""
    return _built_surface(kind, jnp.asarray(y), jnp.asarray(bracket), aux)


@functools.partial(jax.jit, static_argnums=0)
def _built_surface(kind, y, bracket, aux):
    return build_surface(kind, y, bracket, aux)


def initial_starts(kind: str, n_starts: int):
    """Start points (K, n) or (K,) and the initial simplex step of each parameter (n,) (None for the
    one-parameter kinds, searched by golden section)."""
    if kind in ("plane", "world-plane"):
        return jnp.full((n_starts,), 0.5), None
    n = N_PARAMS[kind]
    # Steps: the whole bracket in t (sigmoid(+-1) = 0.27 / 0.73), ~15 degrees of tilt or axis, a factor 2 in
    # radius / scale.
    steps = {"tilted-plane": [1.0, 0.3, 0.3], "cylinder": [1.0, math.log(2.0), 0.35],
             "half-sphere": [1.0, math.log(2.0), math.log(2.0), math.log(2.0)], "dem": [1.0]}[kind]
    return jnp.zeros((n_starts, n)), jnp.asarray(steps, jnp.float32)


def dem_aux(kind: str, dem: HeightField | None, aux0: dict) -> dict:
    """The constants "dem" (the field at offset 0) and "dem_level" (its median height, m) of kind "dem", else {}.

    Raises:
        SurfaceError: a view axis parallel to the world planes Z = const (no offset moves the field along it).
    """
    if kind != "dem":
        return {}
    if abs(float(aux0["g"])) < 1e-3:
        raise SurfaceError("the view axis is parallel to the world planes Z = const: moving the DEM vertically "
                           "does not move it along the view")
    level = float(np.median(np.asarray(dem.heights)))
    return {"dem": dem.with_offset(0.0), "dem_level": jnp.asarray(level, jnp.float32)}
