"""Every sampler of the integrator ("shift", "plane", "points") gives the integral of the reference formulation,
on random poses, asymmetric sizes (H != W, a view of another size) and uint8 RGB, float grey and masked images."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import peeropt as po
from peeropt._integrate import choose_method

# Samplers differ from the reference only in float32 rounding of the projected coordinates (~1e-5 pixel):
# values agree to that times the image gradient (up to 255 grey levels a pixel for random uint8 pixels), and a
# sample that lands within rounding of an image border may be in for one and out for another.
VALUE_ATOL_U8 = 2e-2
VALUE_ATOL_F32 = 1e-4
SAME_WEIGHT_FRACTION = 0.95

H, W = 23, 37


def _recording(n=6, seed=0, rotate=True, dtype=np.uint8, channels=3, z_jitter=True):
    rng = np.random.default_rng(seed)
    f = 30.0
    if dtype == np.uint8:
        images = rng.integers(0, 256, size=(n, H, W, channels), dtype=np.uint8)
    else:
        images = rng.uniform(0, 1, size=(n, H, W, channels)).astype(dtype)
    angles = rng.uniform(-0.06, 0.06, size=(n, 3)) if rotate else np.zeros((n, 3))
    R = np.stack([np.asarray(po.rotation_xyz(*a), np.float64) for a in angles])
    t = np.concatenate([rng.uniform(-0.4, 0.4, (n, 2)), rng.uniform(-0.1, 0.1, (n, 1)) * z_jitter], 1)
    return po.Recording(images=images, rotation=R, translation=t, fx=np.full(n, f), fy=np.full(n, f * 1.1),
                        cx=np.full(n, (W - 1) / 2 + 0.7), cy=np.full(n, (H - 1) / 2 - 0.4))


def _assert_same(a, b, atol):
    # A recorded camera used as the view maps its own image's border pixels exactly onto the border of the
    # valid range (u = 0 or W - 1), where rounding decides: compare inside a one-pixel frame.
    wa, wb = np.asarray(a.weight)[1:-1, 1:-1], np.asarray(b.weight)[1:-1, 1:-1]
    same = np.isclose(wa, wb, atol=1e-4)
    assert same.mean() >= SAME_WEIGHT_FRACTION, same.mean()
    assert (wa > 0).mean() > 0.3
    err = np.abs(np.asarray(a.image)[1:-1, 1:-1] - np.asarray(b.image)[1:-1, 1:-1])[same]
    assert err.max() <= atol, err.max()
    assert np.all(np.isfinite(np.asarray(a.image)))


def _views(rec):
    other = po.view_camera(po.Pose(po.rotation_xyz(0.02, -0.03, 0.01), jnp.array([0.1, -0.05, 0.0])), 31, 19,
                           fov_deg=55.0)
    return [len(rec) // 2, 1, other]


def test_plane_and_points_paths_match_reference_on_random_planes(seed=0):
    rec = _recording(seed=seed)
    rng = np.random.default_rng(seed + 10)
    planes = [po.Plane.at_distance(float(rng.uniform(3, 8)), float(rng.uniform(-0.3, 0.3)),
                                   float(rng.uniform(-0.3, 0.3))), po.Plane.world_z(float(rng.uniform(3, 8)))]
    for plane, views in zip(planes, (_views(rec), _views(rec)[:1])):
        for view in views:
            ref = po.integrate(rec, plane, view, method="reference")
            # The points path does not depend on the plane's frame: once is enough.
            for method in ("plane", "points") if plane.frame == "view" else ("plane",):
                _assert_same(po.integrate(rec, plane, view, method=method), ref, VALUE_ATOL_U8)


def test_paths_with_masks_and_float_images():
    rec = _recording(dtype=np.float32, channels=1, seed=3)
    alpha = np.random.default_rng(4).uniform(0.2, 1.0, size=(len(rec), H, W)).astype(np.float32)
    plane = po.Plane.at_distance(5.0, 0.1, -0.2)
    ref = po.integrate(rec, plane, 2, alpha=alpha, method="reference")
    for method in ("plane", "points"):
        _assert_same(po.integrate(rec, plane, 2, alpha=alpha, method=method), ref, VALUE_ATOL_F32)


@pytest.mark.parametrize("kind", ["cylinder", "half-sphere"])
def test_points_path_matches_reference_on_curved_surfaces(kind):
    rec = _recording(seed=5)
    surf = {"cylinder": po.Cylinder(jnp.array([0.0, 0.0, 7.0]), jnp.array([0.0, 1.0, 0.2]), jnp.float32(2.5)),
            "half-sphere": po.HalfSphere.create(5.0, sx=4.0, sy=3.0, sz=1.5, rx=0.1, ry=-0.1)}[kind]
    assert choose_method(rec, surf, rec.camera(3)) == "points"
    _assert_same(po.integrate(rec, surf, 3), po.integrate(rec, surf, 3, method="reference"), VALUE_ATOL_U8)


def test_shift_path_is_chosen_for_translations_and_matches_reference(dtype=np.uint8):
    # (float images on the shift path: test_fast_paths_have_the_reference_gradients)
    rec = _recording(rotate=False, z_jitter=False, dtype=dtype, seed=6)
    atol = VALUE_ATOL_U8 if dtype == np.uint8 else VALUE_ATOL_F32
    plane = po.Plane.at_distance(4.5)
    assert choose_method(rec, plane, rec.camera(2)) == "shift"
    # Not a translation: a rotated recording, a tilted plane, a view with other intrinsics.
    assert choose_method(_recording(seed=6), plane, rec.camera(2)) == "plane"
    assert choose_method(rec, po.Plane.at_distance(4.5, 0.2), rec.camera(2)) == "plane"
    assert choose_method(rec, plane, _views(rec)[2]) == "plane"
    alpha = np.random.default_rng(7).uniform(0.0, 1.0, size=(len(rec), H, W)).astype(np.float32)
    alpha[:, :3] = 0
    for a in (None, alpha):
        for view in (2, 0) if a is None else (2,):
            ref = po.integrate(rec, plane, view, alpha=a, method="reference")
            _assert_same(po.integrate(rec, plane, view, alpha=a), ref, atol)
    # A focal stack runs one shift pass per layer.
    stack = po.focal_stack(rec, [3.0, 4.5, 9.0], 2)
    for k, d in enumerate([3.0, 4.5, 9.0]):
        ref = po.integrate(rec, po.Plane.at_distance(d), 2, method="reference")
        _assert_same(po.Integral(stack.image[k], stack.weight[k]), ref, atol)


def test_shift_path_with_integer_shifts_and_large_offsets():
    """Shifts that put samples exactly on image borders, and cameras that see nothing of the view."""
    f = 30.0
    n = 5
    t = np.zeros((n, 3))
    t[:, 0] = np.array([-60, -2, 0, 3, 45]) * 4.0 / f  # disparities in pixels at distance 4
    t[:, 1] = np.array([0, 1, 0, -5, 0]) * 4.0 / f
    images = np.random.default_rng(8).integers(0, 256, size=(n, H, W, 3), dtype=np.uint8)
    rec = po.Recording(images=images, rotation=np.tile(np.eye(3), (n, 1, 1)), translation=t, fx=f, fy=f,
                       cx=(W - 1) / 2, cy=(H - 1) / 2)
    plane = po.Plane.at_distance(4.0)
    assert choose_method(rec, plane, rec.camera(2)) == "shift"
    out = po.integrate(rec, plane, 2)
    ref = po.integrate(rec, plane, 2, method="reference")
    _assert_same(out, ref, VALUE_ATOL_U8)
    assert set(np.unique(np.asarray(out.weight))) <= {0.0, 1.0, 2.0, 3.0, 4.0, 5.0}


def test_fast_paths_have_the_reference_gradients():
    rec = _recording(n=4, dtype=np.float32, channels=1, rotate=False, z_jitter=False, seed=9)
    with jax.enable_x64(True):
        images = jnp.asarray(rec.images, jnp.float64)
        cams = rec.cameras(jnp.float64)
        view = rec.camera(1, jnp.float64)

        def loss(d, shift, method):
            cams2 = po.Camera(cams.intrinsics, po.Pose(cams.T_world_camera.rotation,
                                                       cams.T_world_camera.translation.at[0, 0].add(shift)))
            out = po.integrate_arrays(images, cams2, view, po.Plane.at_distance(d), method=method)
            return jnp.mean(out.image[..., 0] ** 2 * (out.weight > 3.5))

        args = (jnp.float64(4.3), jnp.float64(0.01))
        ref = jax.grad(loss, argnums=(0, 1))(*args, "reference")
        for method in ("shift", "plane"):
            np.testing.assert_allclose(float(loss(*args, method)), float(loss(*args, "reference")), rtol=1e-9)
            got = jax.grad(loss, argnums=(0, 1))(*args, method)
            np.testing.assert_allclose(np.array(got), np.array(ref), rtol=1e-6, atol=1e-12)


def test_unknown_method_and_plane_only_methods_are_refused():
    rec = _recording(n=3)
    with pytest.raises(ValueError, match="method"):
        po.integrate(rec, po.Plane.at_distance(4.0), method="fastest")
    with pytest.raises(po.SurfaceError, match="needs a Plane"):
        po.integrate(rec, po.Sphere(jnp.zeros(3), jnp.float32(5.0)), method="plane")


def test_pallas_kernel_matches_plane_path_in_interpret_mode():
    """The GPU kernel's arithmetic, run by the Pallas interpreter on the CPU."""
    from peeropt import _integrate, _kernels, _pallas

    rec = _recording(n=3, seed=11)
    src, packed, cams = _integrate._device_arrays(rec)
    plane = po.Plane.at_distance(5.0, 0.1, -0.1)
    for view in _views(rec)[2:]:  # a view of another size than the images
        _, hit = _integrate._view_points(plane, view, jnp.float32)
        n, d = _integrate._view_plane(plane, view, jnp.float32)
        maps = _kernels.plane_maps(cams, view, n, d, jnp.float32)
        sums, weight = _pallas.plane_sums(src, maps, hit, channels=packed, width=W, height=H,
                                          view_width=view.intrinsics.width, view_height=view.intrinsics.height,
                                          block=128, unroll=3, interpret=True)
        image, weight = _integrate._normalise(jnp.stack(sums, -1), weight)
        _assert_same(po.Integral(image, weight), po.integrate(rec, plane, view, method="plane"), VALUE_ATOL_U8)
