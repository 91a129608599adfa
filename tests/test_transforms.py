"""One harness for the pure functions of the public API: eager = jit = vmap, and gradients where defined.

Each case is a function of a tuple of float32 arrays returning a pytree of arrays, an argument maker, and
whether it is differentiable in its first argument. The harness checks, for every case:
  - the function under `jax.disable_jit()` equals the jitted function (TRANSFORM_F32, relative to the scale);
  - `jax.vmap` over a batch of three argument sets equals the three jitted calls one by one;
  - where differentiable: the gradient of the sum of the outputs is finite, not identically zero, the same
    eager and jitted, and its directional derivative matches a central difference (float32, 5e-3 relative).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import TRANSFORM_F32

import peeropt as po

INTR = po.pinhole_from_fov(50.0, 20, 14)  # W != H on purpose
VIEW = po.Camera(INTR, po.Pose.identity())


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    fn: Callable
    make: Callable[[np.random.Generator], tuple]
    grad: bool = True
    rtol: float = TRANSFORM_F32  # eager vs jit vs vmap, relative to the output's scale


def _f32(*a):
    return tuple(np.asarray(x, np.float32) for x in a)


def _pose(r, t):
    return po.Pose(po.rotation_xyz(r[0], r[1], r[2]), t)


def _rays():
    return jnp.asarray(INTR.rays()).reshape(-1, 3)


def _images(rng, n=3):
    return rng.uniform(0.0, 1.0, (n, INTR.height, INTR.width, 1)).astype(np.float32)


def _cameras(offsets):
    n = offsets.shape[0]
    t = jnp.concatenate([offsets, jnp.zeros((n, 1), offsets.dtype)], axis=-1)
    return po.Camera(po.Intrinsics(jnp.full(n, INTR.fx), jnp.full(n, INTR.fy), jnp.full(n, INTR.cx),
                                   jnp.full(n, INTR.cy), INTR.width, INTR.height),
                     po.Pose(jnp.broadcast_to(jnp.eye(3), (n, 3, 3)), t))


def _integral(distance, offsets, images):
    out = po.integrate_arrays(images, _cameras(offsets), VIEW, po.Plane.at_distance(distance[0]), method="plane")
    return out.image, out.weight


CASES = [
    Case("rotation_xyz", lambda a: po.rotation_xyz(a[0], a[1], a[2]),
         lambda rng: _f32(rng.uniform(-0.5, 0.5, 3))),
    Case("pose_apply_inverse_compose",
         lambda r, t, x: (_pose(r, t).apply(x), _pose(r, t).inverse().apply(x),
                          _pose(r, t).compose(_pose(-r, t)).as_matrix()),
         lambda rng: _f32(rng.uniform(-0.5, 0.5, 3), rng.normal(size=3), rng.normal(size=(5, 3)))),
    Case("look_at", lambda eye, target: (po.look_at(eye, target).rotation, po.look_at(eye, target).translation),
         lambda rng: _f32(rng.normal(size=3) * 0.3, np.array([0.0, 0.0, 5.0]) + rng.normal(size=3) * 0.3)),
    Case("intrinsics_project", lambda p: INTR.project(p),
         lambda rng: _f32(np.concatenate([rng.normal(size=(6, 2)), rng.uniform(2, 5, (6, 1))], -1))),
    Case("plane_intersect",
         lambda a: po.Plane.at_distance(a[0], tilt_x=a[1], tilt_y=a[2]).intersect(jnp.zeros(3), _rays()),
         lambda rng: _f32([rng.uniform(2.0, 6.0), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])),
    Case("sphere_intersect",
         lambda c, r: po.Sphere(c, r[0]).intersect(jnp.zeros(3), _rays()),
         # radius well above the 4.1 m at which the corner rays would graze the sphere
         lambda rng: _f32(np.array([0.0, 0.0, 8.0]) + rng.normal(size=3) * 0.2, [rng.uniform(6.5, 7.5)])),
    Case("cylinder_intersect",
         lambda p, r: po.Cylinder(p, jnp.array([0.0, 1.0, 0.0]), r[0]).intersect(jnp.zeros(3), _rays()),
         lambda rng: _f32(np.array([0.0, 0.0, 9.0]) + rng.normal(size=3) * 0.2, [rng.uniform(5.0, 7.0)])),
    Case("half_sphere_intersect",
         lambda a: po.HalfSphere.create(a[0], sx=a[1], sy=a[1], sz=a[2]).intersect(jnp.zeros(3), _rays()),
         lambda rng: _f32([rng.uniform(4.0, 6.0), rng.uniform(20.0, 30.0), rng.uniform(1.0, 2.0)])),
    Case("surface_points", lambda a: po.surface_points(po.Plane.at_distance(a[0], tilt_x=a[1]), VIEW),
         lambda rng: _f32([rng.uniform(2.0, 6.0), rng.uniform(-0.3, 0.3)])),
    # integrate_arrays: eager = jit = vmap and float64 finite-difference gradients live in tests/test_integrate.py
    # (test_eager_jit_vmap_and_focal_stack_agree, test_gradients_match_finite_differences_float64); op-by-op
    # eager runs of its scan cost a minute here.
    Case("vdvi", lambda rgb: po.vdvi(rgb), lambda rng: _f32(rng.uniform(0.1, 1.0, (4, 5, 3)))),
    Case("ramp", lambda s: po.ramp(s, 0.1, -0.2, 0.4), lambda rng: _f32(rng.uniform(-0.15, 0.35, (4, 5)))),
    # With a given noise level: the estimated one is a median, held constant in the gradient by design. The
    # noise correction subtracts nearly equal sums, so reordered float32 sums differ by up to ~1e-4.
    Case("focus_measure", lambda img, w: po.focus_measure(img, w, min_weight=0.5, view_noise=0.02),
         lambda rng: _f32(rng.uniform(0.0, 1.0, (16, 20)), np.full((16, 20), 3.0)), rtol=2e-4),
    Case("estimate_view_noise", lambda img, w: po.estimate_view_noise(img, w, min_weight=0.5),
         lambda rng: _f32(rng.uniform(0.0, 1.0, (16, 20)), np.full((16, 20), 3.0)), grad=False),
]


def _leaves(tree):
    return [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(tree)]


def _close(a, b, rtol=TRANSFORM_F32, what=""):
    la, lb = _leaves(a), _leaves(b)
    assert len(la) == len(lb), what
    for x, y in zip(la, lb):
        assert x.shape == y.shape, (what, x.shape, y.shape)
        scale = max(1.0, float(np.max(np.abs(y), initial=0.0)))
        # Booleans and hit masks must agree exactly; floats within rounding of the output's scale.
        np.testing.assert_allclose(x, y, rtol=0, atol=rtol * scale, err_msg=what)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_eager_equals_jit_equals_vmap(case):
    rng = np.random.default_rng(7)
    args = [case.make(rng) for _ in range(3)]
    jitted = jax.jit(case.fn)
    outs = [jitted(*a) for a in args]
    with jax.disable_jit():
        _close(case.fn(*args[0]), outs[0], rtol=case.rtol, what=f"{case.name}: eager vs jit")
    stacked = tuple(np.stack(parts) for parts in zip(*args))
    batched = jax.jit(jax.vmap(case.fn))(*stacked)
    for i, out in enumerate(outs):
        _close(jax.tree_util.tree_map(lambda x: x[i], batched), out, rtol=case.rtol,
               what=f"{case.name}: vmap item {i}")


def _scalar(case):
    def total(x0, *rest):
        leaves = jax.tree_util.tree_leaves(case.fn(x0, *rest))
        return sum(jnp.sum(jnp.where(jnp.isfinite(v), v, 0.0)) for v in leaves if jnp.issubdtype(v.dtype,
                                                                                                   jnp.floating))
    return total


@pytest.mark.parametrize("case", [c for c in CASES if c.grad], ids=lambda c: c.name)
def test_gradients_are_finite_consistent_and_match_differences(case):
    rng = np.random.default_rng(11)
    args = case.make(rng)
    total = _scalar(case)
    g = jax.jit(jax.grad(total))(*args)
    with jax.disable_jit():
        g_eager = jax.grad(total)(*args)
    g = np.asarray(g, np.float64)
    assert np.all(np.isfinite(g)), case.name
    assert np.any(g != 0), f"{case.name}: gradient identically zero"
    _close(g_eager, g, rtol=1e-4, what=f"{case.name}: eager vs jit gradient")
    direction = rng.normal(size=np.shape(args[0])).astype(np.float32)
    h = 1e-2 * max(1.0, float(np.max(np.abs(args[0]))))
    f = jax.jit(total)
    plus = float(f(args[0] + h * direction, *args[1:]))
    minus = float(f(args[0] - h * direction, *args[1:]))
    numeric = (plus - minus) / (2 * h)
    analytic = float(np.sum(g * direction))
    assert abs(numeric - analytic) <= 5e-3 * max(1.0, abs(analytic), abs(numeric)), (case.name, numeric, analytic)


def test_integrate_arrays_takes_numpy_images_under_grad():
    """Images straight from numpy (as a loader returns them), differentiated in the focal distance."""
    rng = np.random.default_rng(3)
    images, offsets = _images(rng, n=2), np.asarray(rng.normal(size=(2, 2)) * 0.05, np.float32)
    g = jax.jit(jax.grad(lambda d: jnp.sum(_integral(d, offsets, images)[0])))(np.float32([4.0]))
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
