"""The integrator's dispatch rules: which backend each (method, kind of call) runs, and the refusals."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import peeropt as po
from peeropt._integrate import api
from peeropt._integrate.dispatch import METHODS, Backend, Facts, Method, parse_method, pick


def _facts(plane=True, pallas=False, cpu=False, shift=False, cpu_error=None, pallas_shift=None):
    def check_cpu():
        if cpu_error:
            raise ValueError(cpu_error)

    return Facts(plane=plane, pallas_applies=lambda: pallas, cpu_applies=lambda: cpu, check_cpu=check_cpu,
                 is_shift=lambda: shift, pallas_shift=lambda: shift if pallas_shift is None else pallas_shift)


# (method, facts, backend): every rule of `pick`, for planes and other surfaces.
CASES = [
    ("auto", _facts(pallas=True, cpu=True), Backend.PALLAS),  # GPU, concrete packed uint8
    ("auto", _facts(pallas=True, cpu=True, shift=True), Backend.PALLAS_SHIFT),  # pure translations
    ("auto", _facts(pallas=True, shift=True, pallas_shift=False), Backend.PALLAS),  # turned cameras: not asked
    ("auto", _facts(plane=False, pallas=True, cpu=True), Backend.CPU),  # pallas is planar only
    ("auto", _facts(cpu=True), Backend.CPU),  # CPU backend, concrete
    ("auto", _facts(cpu=True, shift=True), Backend.CPU_SHIFT),
    ("auto", _facts(shift=True), Backend.SHIFT),  # neither kernel applies (e.g. traced): XLA
    ("auto", _facts(), Backend.PLANE),
    ("auto", _facts(plane=False), Backend.POINTS),
    ("xla", _facts(pallas=True, cpu=True, shift=True), Backend.PLANE),  # no look at values
    ("xla", _facts(plane=False, cpu=True), Backend.POINTS),
    ("plane", _facts(shift=True, cpu=True), Backend.SHIFT),
    ("plane", _facts(pallas=True, cpu=True), Backend.PLANE),
    ("shift", _facts(), Backend.SHIFT),
    ("points", _facts(cpu=True, pallas=True), Backend.POINTS),
    ("points", _facts(plane=False), Backend.POINTS),
    ("reference", _facts(cpu=True), Backend.REFERENCE),
    ("reference", _facts(plane=False), Backend.REFERENCE),
    ("pallas", _facts(), Backend.PALLAS),
    ("pallas", _facts(shift=True), Backend.PALLAS),  # as asked: the general kernel
    ("cpu", _facts(), Backend.CPU),
    ("cpu", _facts(shift=True), Backend.CPU_SHIFT),
    ("cpu", _facts(plane=False, shift=True), Backend.CPU),
]


@pytest.mark.parametrize("method, facts, backend", CASES)
def test_pick_follows_the_rules(method, facts, backend):
    assert pick(method, facts) is backend
    assert pick(Method(method), facts) is backend


def test_every_method_has_a_rule_and_the_names_are_the_accepted_strings():
    assert set(METHODS) == {m for m, _, _ in CASES}
    assert METHODS == ("auto", "xla", "plane", "shift", "points", "reference", "pallas", "cpu")
    assert parse_method("plane") is Method.PLANE and Method.PLANE == "plane"


def test_unknown_method_is_an_error_naming_the_accepted_ones():
    with pytest.raises(ValueError, match="method must be one of") as info:
        pick("fastest", _facts())
    for name in METHODS:
        assert repr(name) in str(info.value)


@pytest.mark.parametrize("method", ["plane", "shift", "pallas"])
def test_planar_methods_refuse_other_surfaces(method):
    with pytest.raises(po.SurfaceError, match=f"method '{method}' needs a Plane, got Sphere"):
        pick(method, _facts(plane=False), "Sphere")


def test_explicit_cpu_reports_why_it_cannot_run():
    with pytest.raises(ValueError, match="concrete"):
        pick("cpu", _facts(cpu_error="method 'cpu' runs on concrete arrays only"))
    assert pick("auto", _facts(cpu_error="never asked")) is Backend.PLANE  # auto asks only where it applies


def _recording(n=4, h=12, w=16, rotate=True):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(n, h, w, 3), dtype=np.uint8)
    angles = rng.uniform(-0.05, 0.05, size=(n, 3)) * rotate
    R = np.stack([np.asarray(po.rotation_xyz(*a), np.float64) for a in angles])
    t = np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), np.zeros((n, 1))], 1)
    f = 20.0
    return po.Recording(images=images, rotation=R, translation=t, fx=np.full(n, f), fy=np.full(n, f),
                        cx=np.full(n, (w - 1) / 2), cy=np.full(n, (h - 1) / 2))


def test_the_entry_points_give_pick_the_facts_of_the_call(monkeypatch):
    """integrate and integrate_arrays on real inputs: the backend that runs, concrete and traced."""
    seen = []
    real_pick = api.pick

    def spy(method, facts, kind="the surface"):
        seen.append(real_pick(method, facts, kind))
        return seen[-1]

    monkeypatch.setattr(api, "pick", spy)
    rec, flat = _recording(), _recording(rotate=False)
    plane = po.Plane.at_distance(4.0)
    fastest = {"gpu": Backend.PALLAS, "cpu": Backend.CPU if api._numba_installed() else Backend.PLANE}
    po.integrate(rec, plane, 1)
    assert seen[-1] is fastest.get(jax.default_backend(), Backend.PLANE)
    po.integrate(flat, plane, 1)  # pure translations: the gather-free forms, for one plane and for stacks
    cpu_flat = Backend.CPU_SHIFT if api._numba_installed() else Backend.SHIFT
    assert seen[-1] is {"gpu": Backend.PALLAS_SHIFT, "cpu": cpu_flat}.get(jax.default_backend(), Backend.SHIFT)
    po.focal_stack(flat, [3.0, 4.0], 1)
    assert seen[-1] is {"gpu": Backend.PALLAS_SHIFT, "cpu": cpu_flat}.get(jax.default_backend(), Backend.SHIFT)
    po.integrate(flat, plane, 1, method="plane")
    assert seen[-1] is Backend.SHIFT
    po.integrate(flat, plane, 1, method="xla")
    assert seen[-1] is Backend.PLANE
    images, cams, view = jnp.asarray(rec.images), rec.cameras(), rec.camera(1)
    po.integrate_arrays(images, cams, view, plane)  # the default "xla"
    assert seen[-1] is Backend.PLANE
    po.integrate_arrays(images, cams, view, po.Sphere(jnp.zeros(3), jnp.float32(5.0)))
    assert seen[-1] is Backend.POINTS
    # Traced: a differentiable backend whatever "auto" would take for concrete inputs.
    jax.grad(lambda d: po.integrate(rec, po.Plane.at_distance(d), 1).image.mean())(jnp.float32(4.0))
    assert seen[-1] is Backend.PLANE
    jax.jit(lambda im: po.integrate_arrays(im, cams, view, plane, method="auto").image)(images)
    assert seen[-1] is Backend.PLANE
    with pytest.raises(ValueError, match="method must be one of"):
        po.integrate_arrays(images, cams, view, plane, method="fastest")


def test_parallel_cameras_precheck_admits_translations_and_rejects_turned_cameras_or_other_intrinsics():
    """The Pallas kernel's cheap test before `_is_shift`: it must hold wherever translations do (else the
    gather-free kernel is never taken), and may reject only cameras that are turned or differ in intrinsics."""
    flat, turned = _recording(rotate=False), _recording()
    plane = po.Plane.at_distance(4.0)
    for i in range(len(flat)):
        view = api.resolve_view(flat, i)
        assert api._is_shift(flat, plane, view) and api._parallel_cameras(flat, view)
        assert not api._parallel_cameras(turned, api.resolve_view(turned, i))
    other = po.view_camera(po.Pose(jnp.eye(3), jnp.zeros(3)), 16, 12, fov_deg=55.0)
    assert not api._parallel_cameras(flat, other)
