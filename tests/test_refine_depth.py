"""The view's depth map of pose refinement without masks (`RefinePosesOptions.depth = "sweep"`): occluder pixels
are put in front of the surface on their own rays and target pixels stay on it; "auto" sweeps only unmasked
recordings with enough views; the report says what ran; bad depth options are named."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

import peeropt as po
from peeropt._autofocus.geometry import sweep_geometry
from peeropt._refine import depth as depth_map
from peeropt._refine.corrections import bounds
from peeropt._refine.objective import grey_transform, make_level, view_points

SCENES = Path(__file__).resolve().parents[1] / "configs" / "scenes"


@pytest.fixture(scope="module")
def foliage():
    """21 views of 128 x 96 of leaves (density 0.45, 0.8-2.4 m) in front of a target plane at 4 m, true poses."""
    import dataclasses

    scene = po.load_scene(SCENES / "dense_foliage.toml")
    scene = scene.replace(foliage=dataclasses.replace(scene.foliage, density=0.45))
    return po.simulate(scene, "horizontal", samples=21, aperture=0.25, size=(128, 96), seed=3, with_masks=True)


def test_depth_sweep_puts_occluder_pixels_in_front_and_leaves_the_target_on_its_plane(foliage):
    rec, gt = foliage
    v, target = len(rec) // 2, float(gt.target_distance)
    level = make_level(rec, grey_transform(rec), rec.masks, v, 1, 0.0)
    b = jnp.asarray(bounds(0.1, 0.02, (True,) * 6), jnp.float32)
    pts, hit = view_points(po.Plane.at_distance(target), level, rec.rotation[v], rec.translation[v])
    aperture = sweep_geometry(rec, rec.camera(v))[0]
    (X, Y, Z), hit2, frac = depth_map.depth_points(jnp.zeros((len(rec), 6), jnp.float32), b, level, pts, hit, v,
                                                   aperture, (0.1, 1.0), 1.0, 0.7)
    X, Y, Z = (np.asarray(a) for a in (X, Y, Z))
    np.testing.assert_array_equal(np.asarray(hit2), np.asarray(hit))
    moved = Z < target * (1 - 1e-5)
    assert abs(moved.mean() - frac) < 1e-9 and frac > 0.04, frac
    occluder = cv2.resize(gt.masks[v].astype(np.float32), (level.width, level.height),
                          interpolation=cv2.INTER_AREA) > 0.5
    # Mostly leaf pixels leave the plane (0.45 of the view is leaves: chance would give about that) ...
    assert (moved & occluder).sum() / moved.sum() > 0.7
    # ... the target's pixels stay on it ...
    assert (moved & ~occluder).sum() / (~occluder).sum() < 0.05
    # ... and every moved point lies in front of the surface, inside the range, on its own pixel's ray.
    fA = float(level.view[0]) * aperture
    assert Z[moved].max() <= 1.0 / (1.0 / target + depth_map.GAP_PX / fA) * (1 + 1e-5)
    assert Z[moved].min() >= 0.1 * target * (1 - 1e-5)
    fx, fy, cx, cy = (float(c) for c in np.asarray(level.view))
    u, w = np.meshgrid(np.arange(level.width), np.arange(level.height))
    np.testing.assert_allclose(X[moved] / Z[moved], (u[moved] - cx) / fx, atol=1e-5)
    np.testing.assert_allclose(Y[moved] / Z[moved], (w[moved] - cy) / fy, atol=1e-5)
    np.testing.assert_array_equal(Z[~moved], np.asarray(pts[2])[~moved])


def test_depth_auto_sweeps_only_unmasked_recordings_with_enough_views():
    import dataclasses

    from peeropt._refine.refine import AUTO_SWEEP_VIEWS, _depth_mode

    rec, _ = po.plane_recording(width=64, height=48, samples=AUTO_SWEEP_VIEWS, aperture=0.25, distance=2.0,
                                texture=po.random_texture(5, cell=0.05))
    plane, opts = po.Plane.at_distance(2.0), po.RefinePosesOptions(levels=(4, 2), rounds=1, max_steps=2)
    _, rep = po.refine_poses(rec, plane, options=opts)
    assert rep.depth == "sweep" and len(rep.off_surface) == 2 and all(0 <= f <= 1 for f in rep.off_surface)
    back = po.RefineReport.from_dict(json.loads(json.dumps(rep.to_dict())))
    assert back.depth == "sweep" and back.off_surface == rep.off_surface
    assert back.timings == rep.timings and all(t["depth"] > 0 for t in rep.timings)  # the sweep ran per level
    masked = rec.with_masks(np.ones(rec.images.shape[:3], np.float32))
    stack = po.stack_surfaces([plane, po.Plane.at_distance(1.0)])
    few = rec.subset(slice(0, AUTO_SWEEP_VIEWS - 1))
    assert _depth_mode(masked, plane, opts) == "surface"  # masks keep the occluders out already
    assert _depth_mode(few, plane, opts) == "surface"
    assert _depth_mode(rec, stack, opts) == "surface"
    assert _depth_mode(rec, plane, dataclasses.replace(opts, refine_surface=True)) == "surface"
    assert _depth_mode(few, plane, dataclasses.replace(opts, depth="sweep")) == "sweep"
    assert _depth_mode(rec, plane, dataclasses.replace(opts, depth="surface")) == "surface"
    with pytest.raises(po.OptionError, match="stack"):
        _depth_mode(rec, stack, dataclasses.replace(opts, depth="sweep"))


def test_auto_loss_is_bounded_only_where_the_sweep_moves_pixels_off_the_surface(monkeypatch):
    from peeropt._refine import refine as R
    from peeropt._refine.options import AUTO_BOUNDED_OFF_SURFACE

    assert R.auto_loss("sweep", AUTO_BOUNDED_OFF_SURFACE) == "geman-mcclure"
    assert R.auto_loss("sweep", 0.5 * AUTO_BOUNDED_OFF_SURFACE) == "charbonnier"
    assert R.auto_loss("surface", 0.5) == "charbonnier"  # masks, stacks, few views: no sweep, no bounded loss
    rec, _ = po.plane_recording(width=64, height=48, samples=R.AUTO_SWEEP_VIEWS, aperture=0.25, distance=2.0,
                                texture=po.random_texture(5, cell=0.05))
    plane, opts = po.Plane.at_distance(2.0), po.RefinePosesOptions(levels=(4, 2), rounds=1, max_steps=2)
    seen, real_round = [], R.consistency_round

    def spy(z, b, free, level, pts, hit, fit, *rest):
        seen.append(fit.loss)
        return real_round(z, b, free, level, pts, hit, fit, *rest)

    monkeypatch.setattr(R, "consistency_round", spy)
    # The first level's fraction decides for every level (the sweep's own answer replaced: 40 % or none moved).
    for first, loss in ((0.4, "geman-mcclure"), (0.0, "charbonnier")):
        fractions = iter([first, 0.4])
        monkeypatch.setattr(R, "depth_points", lambda z, b, level, pts, hit, *a: (pts, hit, next(fractions)))
        seen.clear()
        _, rep = po.refine_poses(rec, plane, options=opts)
        assert rep.loss == loss and seen == [loss, loss] and rep.off_surface == (first, 0.4)
        assert po.RefineReport.from_dict(json.loads(json.dumps(rep.to_dict()))).loss == loss
    fractions = iter([0.4, 0.4])  # occluders found, but the loss is given
    _, rep = po.refine_poses(rec, plane, options=dataclasses.replace(opts, loss="charbonnier"))
    assert rep.loss == "charbonnier" and seen[-2:] == ["charbonnier", "charbonnier"]  # an explicit loss stays


@pytest.mark.parametrize("bad, match", [
    ({"depth": "dense"}, "depth must be one of"),
    ({"depth_range": (1.0, 0.5)}, "depth_range"),
    ({"depth_step_px": 0.0}, "depth_step_px"),
    ({"depth_margin": 0.0}, "depth_margin"),
    ({"depth": "sweep", "refine_surface": True}, "refine the surface"),
])
def test_bad_depth_options_are_named(bad, match):
    with pytest.raises(po.OptionError, match=match):
        po.RefinePosesOptions(**bad)


@pytest.mark.parametrize("masked", [False, True])
def test_the_cpu_sweep_gives_the_xla_sweeps_costs_under_corrections(foliage, masked):
    """The sweep planes' tight spreads of the numba kernel (the CPU's path) and of the XLA sampler agree to float32
    rounding for corrected cameras (a wrong plane map, e.g. the correction's rotation transposed or its shift of
    the wrong sign, moves the samples by pixels and the spreads by far more than this tolerance)."""
    rec, _ = foliage
    v = len(rec) // 2
    level = make_level(rec, grey_transform(rec), rec.masks if masked else None, v, 2, 0.0)
    b = jnp.asarray(bounds(0.1, 0.02, (True,) * 6), jnp.float32)
    z = np.random.default_rng(4).normal(0.0, 0.3, (len(rec), 6)).astype(np.float32)
    depths = np.array([0.9, 1.7, 3.1], np.float32)
    cpu = depth_map._plane_costs_cpu(z, b, level, depths)
    xla = np.asarray(depth_map._plane_costs_xla(jnp.asarray(z), b, level, jnp.asarray(depths)))
    assert cpu.shape == xla.shape == (3, level.height, level.width)
    both = np.isfinite(cpu) & np.isfinite(xla)
    assert both.mean() > 0.9 and (np.isfinite(cpu) != np.isfinite(xla)).mean() < 0.01
    close = np.abs(cpu - xla) <= 1e-4 + 1e-3 * np.abs(xla)
    assert close[both].mean() > 0.99, close[both].mean()
