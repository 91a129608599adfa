"""Visibility: exact measures on procedural scenes, the soft surrogate, masks, and the statistical model."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from peeropt._geometry.cameras import Pose, pinhole_from_fov
from peeropt._geometry.motions import diagonal_shift, horizontal_shift
from peeropt._planning import visibility as vis
from peeropt._scenes import model as sc
from peeropt._scenes import render as rd

INTR = pinhole_from_fov(50.0, 64, 48)
GRID = (32, 24)
# The simple N_eff model against the exact Boolean-model variance: its stated error (see _visibility).
MODEL_REL = 0.25
# Monte Carlo sampling error of a variance over 20000 points of one occluder realisation.
MC_REL = 0.08


def _scene(**kw):
    return sc.Scene(name="t", camera=sc.CameraSpec(50.0, 64, 48), target=sc.Target(distance_m=4.0), **kw)


def _motions(aperture=0.2, n=9):
    h, d = horizontal_shift(aperture, n), diagonal_shift(aperture, n)
    T = Pose(jnp.concatenate([h.T_start_camera.rotation, d.T_start_camera.rotation]),
             jnp.concatenate([h.T_start_camera.translation, d.T_start_camera.translation]))
    return h, d, T


@pytest.fixture(scope="module")
def fence_model():
    h, d, T = _motions()
    fence = sc.Fence(distance_m=1.5, orientation="horizontal", bar_width_m=0.02, spacing_m=0.08)
    model, _ = rd.build_scene_model(_scene(fence=fence), INTR, T)
    return model


def _stats(model, motion, grid=GRID):
    tp = vis.target_points(4.0, INTR, grid=grid, model=model, crop=0.8)
    V = vis.visibility_matrix(model, tp.points_world, motion.T_start_camera, INTR)
    return vis.visibility_stats(V, tp.weight), tp


def test_unoccluded_scene_is_fully_visible():
    h, d, T = _motions()
    model, _ = rd.build_scene_model(_scene(), INTR, T)
    st, tp = _stats(model, h)
    assert float(st.mean) == 1.0 and float(st.seen_fraction) == 1.0 and float(st.std) < 1e-3
    field = vis.occupancy_field(model, (-0.6, 0.6, -0.5, 0.5))
    soft = vis.soft_visibility(field, tp.points_world, h.T_start_camera.translation)
    np.testing.assert_allclose(np.asarray(soft), 1.0)


def test_fully_occluded_scene_is_invisible(fence_model):
    # Bars wider than their spacing close the fence (the scene validator forbids this, the geometry does not).
    closed = eqx.tree_at(lambda m: m.fence.width, fence_model, jnp.float32(0.2))
    h, d, _ = _motions()
    for m in (h, d):
        st, _ = _stats(closed, m)
        assert float(st.mean) == 0.0 and float(st.seen_fraction) == 0.0


def test_horizontal_fence_hides_from_horizontal_motion_but_not_diagonal(fence_model):
    h, d, _ = _motions()
    centre = horizontal_shift(0.0, 1)
    st0, _ = _stats(fence_model, centre)
    sh, _ = _stats(fence_model, h)
    sd, _ = _stats(fence_model, d)
    hidden0 = 1 - float(st0.seen_fraction)
    assert hidden0 > 0.1
    # Sliding along the bars never looks past them; a diagonal sway does.
    assert float(sh.seen_fraction) == pytest.approx(1 - hidden0, abs=1e-6)
    assert float(sd.seen_fraction) > 0.99


def test_stats_eager_jit_vmap_agree():
    V = jax.random.bernoulli(jax.random.PRNGKey(0), 0.6, (5, 7, 40)).astype(jnp.float32)
    w = jnp.ones(40)
    eager = vis.visibility_stats(V[0], w)
    jitted = jax.jit(vis.visibility_stats)(V[0], w)
    mapped = jax.vmap(vis.visibility_stats, in_axes=(0, None))(V, w)
    for a, b, c in zip(eager, jitted, mapped, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)
        np.testing.assert_allclose(a, c[0], rtol=1e-6)


def test_soft_visibility_gradient_matches_finite_differences(fence_model):
    field = vis.occupancy_field(fence_model, (-0.6, 0.6, -0.5, 0.5), texel=0.005, blur=0.02)
    tp = vis.target_points(4.0, INTR, grid=(8, 6), crop=0.5)
    f = lambda c: vis.soft_visibility(field, tp.points_world, c).mean()
    c0 = jnp.asarray([[0.01, 0.013, 0.0]])
    g = jax.grad(f)(c0)
    eps = 2e-4  # well inside a texel (bilinear: piecewise linear) and above float32 rounding
    fd = (f(c0.at[0, 1].add(eps)) - f(c0.at[0, 1].add(-eps))) / (2 * eps)
    assert np.isfinite(np.asarray(g)).all()
    assert float(g[0, 1]) == pytest.approx(float(fd), rel=0.1, abs=1e-3)  # kinks of bilinear sampling
    assert abs(float(g[0, 1])) > 1e-3  # horizontal bars: moving vertically changes what is seen


@pytest.mark.parametrize("density", [0.3, 0.6, 0.8])
@pytest.mark.parametrize("samples", [1, 3, 30])
def test_statistical_model_matches_monte_carlo(density, samples):
    args = (samples, 0.3, 0.05, 1.5, 4.0)
    mc = vis.monte_carlo_visibility(1, density, *args, points=20000)
    assert mc["mean"] == pytest.approx(float(vis.expected_visible_fraction(density)), abs=0.015)
    exact = vis.visibility_variance_boolean(density, *args)
    assert mc["variance"] == pytest.approx(exact, rel=MC_REL)
    assert float(vis.visibility_variance(density, *args)) == pytest.approx(exact, rel=MODEL_REL)


def test_effective_views_saturate():
    assert float(vis.effective_views(100, 0.3, 0.05, 1.5, 4.0)) == pytest.approx(1 + 0.3 * 0.625 / 0.05)
    assert float(vis.effective_views(2, 0.3, 0.05, 1.5, 4.0)) == 2.0
    assert float(vis.effective_views(100, 0.3, 0.05, 1.5, 4.0, aperture_y=0.3)) == pytest.approx(4.75**2)


def test_recording_visibility_from_masks_matches_geometry():
    h, _, _ = _motions(0.2, 5)
    fence = sc.Fence(distance_m=1.5, orientation="horizontal", bar_width_m=0.02, spacing_m=0.08)
    rec, truth = rd.simulate(_scene(fence=fence), h, with_masks=True)
    from peeropt._geometry.surfaces import Plane

    out = vis.recording_visibility(rec, Plane.at_distance(4.0))
    # Horizontal bars, horizontal sway: each target pixel is hidden in all views or none.
    frac = out["visibility"][out["covered"]]
    assert np.mean((frac < 0.05) | (frac > 0.95)) > 0.9
    assert out["seen_fraction"] == pytest.approx(1 - truth.calibration.fence_fraction, abs=0.06)
    with pytest.raises(Exception, match="masks"):
        vis.recording_visibility(dataclasses.replace(rec, masks=None), Plane.at_distance(4.0))


def test_stats_over_framing_views_ignore_views_that_lose_the_point():
    # Point 0 is framed by 2 of 4 views and seen by both; point 1 framed and seen by 1 of 4.
    framed = jnp.asarray([[1, 1], [1, 0], [0, 0], [0, 0]], jnp.float32)
    seen = framed * jnp.asarray([[1, 1], [1, 0], [0, 0], [0, 0]], jnp.float32)
    st = vis.visibility_stats(seen, framed=framed)
    np.testing.assert_allclose(np.asarray(st.per_point), [1.0, 1.0])
    assert float(vis.visibility_stats(seen).mean) == pytest.approx(0.375)  # framing counted as occlusion
    never = vis.visibility_stats(jnp.zeros((3, 2)), framed=jnp.zeros((3, 2)))
    assert float(never.mean) == 0.0 and np.all(np.isfinite(np.asarray(never.per_point)))
