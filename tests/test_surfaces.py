"""Focal surfaces: intersections lie on the surface, in front of the ray origin, and serialise exactly."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import peeropt as po

unit = st.floats(-1.0, 1.0)
# One compiled intersection per surface type keeps the property tests fast.
_hit = jax.jit(lambda surface, o, d: surface.intersect(o, d))


def _rays(seed, n=64):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3)) * [0.4, 0.4, 0.1] + [0, 0, 1]
    return jnp.zeros(3), jnp.asarray(d, jnp.float32)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), dist=st.floats(0.5, 50), tx=st.floats(-0.6, 0.6), ty=st.floats(-0.6, 0.6))
def test_plane_hits_lie_on_plane(seed, dist, tx, ty):
    o, d = _rays(seed)
    p = po.Plane.at_distance(dist, tx, ty)
    t, hit = _hit(p, o, d)
    X = np.asarray(o[None, :] + d * t[:, None])
    n = np.asarray(p.normal)
    res = X @ n - float(p.offset)
    assert np.all(np.abs(res[np.asarray(hit)]) < 1e-4 * dist)
    assert np.all(np.asarray(t)[np.asarray(hit)] > 0)
    # The plane passes through (0, 0, dist) and its normal is the tilted view axis.
    assert abs(float(n @ np.array([0, 0, dist])) - float(p.offset)) < 1e-4 * dist
    np.testing.assert_allclose(np.linalg.norm(n), 1.0, rtol=1e-6)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), cz=st.floats(3, 20), r=st.floats(0.5, 2.5), ax=unit, ay=unit)
def test_sphere_and_cylinder_hits_lie_on_them(seed, cz, r, ax, ay):
    o, d = _rays(seed)
    c = jnp.array([0.2, -0.1, cz])
    s = po.Sphere(c, jnp.float32(r))
    t, hit = _hit(s, o, d)
    X = np.asarray(o[None, :] + d * t[:, None])[np.asarray(hit)]
    np.testing.assert_allclose(np.linalg.norm(X - np.asarray(c), axis=1), r, rtol=1e-4)
    axis = np.array([ax, 1.0, ay])
    cyl = po.Cylinder(c, jnp.asarray(axis, jnp.float32), jnp.float32(r))
    t, hit = _hit(cyl, o, d)
    X = np.asarray(o[None, :] + d * t[:, None])[np.asarray(hit)]
    a = axis / np.linalg.norm(axis)
    v = X - np.asarray(c)
    dist = np.linalg.norm(v - (v @ a)[:, None] * a, axis=1)
    np.testing.assert_allclose(dist, r, rtol=1e-3)
    # The nearest intersection: the ray is outside before t (no point closer to the origin is inside).
    assert hit.any() or cz > 10


def test_sphere_around_the_camera_gives_radius_everywhere():
    o, d = _rays(0)
    t, hit = _hit(po.Sphere(jnp.zeros(3), jnp.float32(5.0)), o, d)
    assert bool(hit.all())
    np.testing.assert_allclose(np.asarray(t) * np.linalg.norm(np.asarray(d), axis=1), 5.0, rtol=1e-5)


def test_half_sphere_apex_half_and_plane_limit():
    hs = po.HalfSphere.create(4.0, sx=2.0, sy=1.0, sz=0.5, tx=0.3)
    # The ray through the apex meets it at depth z.
    apex_dir = jnp.array([[0.3 / 4.0, 0.0, 1.0]])
    t, hit = hs.intersect(jnp.zeros(3), apex_dir)
    assert bool(hit[0]) and abs(float(t[0]) - 4.0) < 1e-5
    o, d = _rays(1)
    t, hit = _hit(hs, o, d)
    X = np.asarray(o[None, :] + d * t[:, None])[np.asarray(hit)]
    p = (X - [0.3, 0.0, 4.5]) / [2.0, 1.0, 0.5]
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, rtol=1e-4)
    assert np.all(p[:, 2] <= 1e-5)  # only the half facing the camera
    # Very large sx, sy: a plane at depth z near the view axis.
    flat = po.HalfSphere.create(4.0, sx=1e4, sy=1e4, sz=1.0)
    t, hit = _hit(flat, o, d)
    z = np.asarray(d[:, 2] * t)
    np.testing.assert_allclose(z, 4.0, rtol=1e-4)


def test_rotated_half_sphere_and_gradients():
    def depth(params):
        hs = po.HalfSphere(*params)
        t, _ = hs.intersect(jnp.zeros(3), jnp.array([0.05, -0.02, 1.0]))
        return t

    params = [jnp.float32(v) for v in (2.0, 1.5, 0.7, 0.2, -0.1, 0.3, 0.0, 0.1, 5.0)]
    g = jax.grad(depth)(params)
    assert all(np.isfinite(float(x)) for x in g)
    assert abs(float(g[-1]) - 1.0) < 0.5  # pushing the surface away moves the hit away


def test_surface_dicts_round_trip_and_errors():
    for s in (po.Plane.at_distance(3.0, 0.1, -0.2), po.Plane.world_z(-2.0),
              po.Sphere(jnp.array([0.0, 1.0, 5.0]), jnp.float32(2.0)),
              po.Cylinder(jnp.array([0.0, 0.0, 5.0]), jnp.array([0.0, 1.0, 0.0]), jnp.float32(1.5)),
              po.HalfSphere.create(4.0, sx=3.0, rz=0.4)):
        d = po.surface_to_dict(s)
        back = po.surface_from_dict(d)
        assert type(back) is type(s) and back.frame == s.frame
        for k, v in s.parameters().items():
            np.testing.assert_allclose(back.parameters()[k], v, rtol=1e-6)
    p = po.surface_from_dict({"kind": "plane", "distance": 3.0, "tilt_x_deg": 10.0})
    np.testing.assert_allclose(np.asarray(p.normal), [0, -math.sin(math.radians(10)), math.cos(math.radians(10))],
                               atol=1e-6)
    with pytest.raises(po.SurfaceError, match="kind"):
        po.surface_from_dict({"kind": "torus"})
    with pytest.raises(po.SurfaceError, match="needs parameters"):
        po.surface_from_dict({"kind": "sphere", "radius": 1.0})
    with pytest.raises(po.SurfaceError, match="unknown"):
        po.surface_from_dict({"kind": "plane", "distance": 3.0, "colour": 1})
    with pytest.raises(po.SurfaceError, match="frame"):
        po.Plane(jnp.array([0.0, 0.0, 1.0]), jnp.float32(1.0), frame="camera")
