"""Compilation counts where the code promises reuse: a second call of another size or other values compiles
nothing new for the jitted core (equinox's `assert_max_traces` idea, read from JAX's compile log)."""

from __future__ import annotations

import contextlib
import logging

import jax
import numpy as np
import pytest

import peeropt as po
from peeropt._scenes.synthetic import plane_recording


@contextlib.contextmanager
def compiled_names():
    """Collect the names of the functions XLA compiles inside the block (e.g. 'jit(render_views)')."""
    names: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if msg.startswith("Compiling "):
                names.append(msg[len("Compiling "):].split(" ")[0])

    handler, logger = Collect(), logging.getLogger("jax")
    old_level, old_flag = logger.level, jax.config.jax_log_compiles
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    jax.config.update("jax_log_compiles", True)
    try:
        yield names
    finally:
        jax.config.update("jax_log_compiles", old_flag)
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def test_the_probe_sees_a_compilation():
    """The log reader works: a fresh jitted function shows up by name (else the tests below could not fail)."""
    @jax.jit
    def probe_function_xyz(x):
        return x * 2 + 1

    with compiled_names() as names:
        probe_function_xyz(np.arange(3.0))
    assert any("probe_function_xyz" in n for n in names), names


@pytest.fixture(scope="module")
def scene_model():
    scene = po.load_scene("sparse_foliage")
    intr = po.pinhole_from_fov(50.0, 48, 32)
    wide = po.horizontal_shift(0.12, 13).T_start_camera  # the model covers the widest motion used below
    model, _ = po.build_scene_model(scene, intr, wide)
    return model, intr, wide


def test_integrate_with_other_values_compiles_nothing():
    """Other distances and tilts of the same kind of plane reuse the compiled integrator. (A fronto-parallel
    plane and a tilted one may take different backends: each kind is warmed up once.)"""
    rec, _ = plane_recording(width=40, height=28, samples=5)
    po.integrate(rec, po.Plane.at_distance(4.0))
    po.integrate(rec, po.Plane.at_distance(4.0, tilt_x=0.05, tilt_y=-0.02))
    with compiled_names() as names:
        po.integrate(rec, po.Plane.at_distance(5.5))
        po.integrate(rec, po.Plane.at_distance(3.0, tilt_x=-0.04, tilt_y=0.03))
    assert names == [], names


def test_rendering_compiles_once_for_any_number_of_views(scene_model):
    """`simulate` renders in chunks of a fixed size (the last one padded): 9 views and then 13 views (both more
    than one chunk of 8) share one compilation of the renderer."""
    from peeropt._scenes.render import render_chunked

    model, intr, wide = scene_model
    take = lambda idx: jax.tree_util.tree_map(lambda a: a[np.asarray(idx)], wide)  # noqa: E731
    render_chunked(model, take(range(9)), intr, 8)
    with compiled_names() as names:
        views = render_chunked(model, take(range(13)), intr, 8)
    assert views.image.shape[0] == 13
    assert not [n for n in names if "render_views" in n], names


def test_visibility_matrix_compiles_once_for_any_number_of_views(scene_model):
    model, intr, wide = scene_model
    pts = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 6), np.linspace(-0.4, 0.4, 5), [4.0]), -1).reshape(-1, 3)
    take = lambda idx: jax.tree_util.tree_map(lambda a: a[np.asarray(idx)], wide)  # noqa: E731
    po.visibility_matrix(model, pts, take([0, 1, 2]), intr, chunk=8)
    with compiled_names() as names:
        vis = po.visibility_matrix(model, pts, take(range(13)), intr, chunk=8)
    assert vis.shape == (13, pts.shape[0])
    assert not [n for n in names if "occluded" in n], names
