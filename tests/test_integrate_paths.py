"""Every sampler of the integrator ("shift", "plane", "points") gives the integral of the reference formulation,
on random poses, asymmetric sizes (H != W, a view of another size) and uint8 RGB, float grey and masked images."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import TRANSFORM_F32

import peeropt as po
from peeropt._integrate.api import choose_method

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
    from peeropt._integrate import api as _integrate
    from peeropt._integrate import pallas as _pallas
    from peeropt._integrate import xla as _kernels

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


# The "cpu" kernel repeats the "plane" path's float32 arithmetic (the same terms in the same order, multiply-adds
# fused), so coverage agrees exactly except for samples within rounding of the hull's border (a recorded camera
# used as the view maps its own border pixels exactly onto it), where XLA's vector and scalar code may round the
# last bit differently: those samples may count in one path and not in the other. Values may round differently
# in the last bit of each blend.
CPU_REL = 1e-4
BORDER_PX = 1e-3


def _border_samples(maps, hit, width, height):
    """(Hv, Wv) number of images whose sample (in float64) lies within BORDER_PX of the hull's border or of
    the front test's threshold, at pixels whose ray meets the plane."""
    vv, uu = np.mgrid[:hit.shape[0], :hit.shape[1]].astype(np.float64)
    q = np.einsum("nrk,khw->nrhw", maps.astype(np.float64), np.stack([uu, vv, np.ones_like(uu)]))
    u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    near = (np.minimum(np.abs(u), np.abs(u - (width - 1))) < BORDER_PX) | (
        np.minimum(np.abs(v), np.abs(v - (height - 1))) < BORDER_PX) | (np.abs(q[:, 3]) < 1e-5)
    return (near & hit).sum(0)


def _assert_cpu_equals_plane(rec, plane, view, alpha=None):
    from peeropt._integrate import api as _integrate

    got = po.integrate(rec, plane, view, alpha=alpha, method="cpu")
    want = po.integrate(rec, plane, view, alpha=alpha, method="plane")
    cam = _integrate.resolve_view(rec, view)
    maps, hit = _integrate._plane_inputs(rec.cameras(), cam, plane)
    np.testing.assert_array_equal(hit, np.asarray(_integrate._plane_hits(cam, plane)))  # host shortcut = per pixel
    wg, ww = np.asarray(got.weight), np.asarray(want.weight)
    border = _border_samples(maps, hit, rec.width, rec.height)
    if alpha is None:
        np.testing.assert_array_equal(wg[border == 0], ww[border == 0])
        assert np.all(np.abs(wg - ww) <= border)
    else:
        np.testing.assert_allclose(wg[border == 0], ww[border == 0], rtol=CPU_REL, atol=CPU_REL)
    same = border == 0
    assert same.mean() > 0.7 and float(ww.max()) > 0
    ig, iw = np.asarray(got.image), np.asarray(want.image)
    if alpha is not None:
        # With masks compare the sums: the mean divides by the blended alpha, which may be tiny.
        ig, iw = ig * wg[..., None], iw * ww[..., None]
    scale = float(np.abs(iw).max())
    np.testing.assert_allclose(ig[same], iw[same], rtol=CPU_REL, atol=CPU_REL * scale)
    return got, maps, hit


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_cpu_kernel_equals_plane_path_on_rotated_cameras_and_other_views(channels):
    rec = _recording(seed=12, channels=channels)
    rng = np.random.default_rng(13)
    planes = [po.Plane.at_distance(float(rng.uniform(3, 8)), float(rng.uniform(-0.3, 0.3)),
                                   float(rng.uniform(-0.3, 0.3))), po.Plane.world_z(float(rng.uniform(3, 8)))]
    # A view turned away from the recording sees the images with part of its field only.
    away = po.view_camera(po.Pose(po.rotation_xyz(0.1, 0.45, -0.05), jnp.array([0.3, 0.0, -0.2])), 41, 17,
                          fov_deg=60.0)
    for plane in planes:
        for view in _views(rec) + [away]:
            out, _, _ = _assert_cpu_equals_plane(rec, plane, view)
            if view is away:
                assert 0 < (np.asarray(out.weight) > 0).mean() < 0.9


def test_cpu_kernel_equals_plane_path_on_a_plane_behind_some_cameras():
    rec = _recording(seed=14)
    # A tilted plane 10 cm ahead of the view, which is itself 5 cm behind some cameras: parts of the plane that
    # the view sees lie behind them.
    plane = po.Plane.at_distance(0.1, 1.0, 0.2)
    out, maps, hit = _assert_cpu_equals_plane(rec, plane, 2)
    vv, uu = np.mgrid[:hit.shape[0], :hit.shape[1]]
    front = np.einsum("nk,khw->nhw", maps[:, 3], np.stack([uu, vv, np.ones_like(uu)]).astype(np.float32)) > 0
    assert np.any(hit & ~front.all(0)) and np.any(hit & front.any(0))


@pytest.mark.parametrize("dtype", [np.uint8, np.float32, np.uint16])
def test_cpu_kernel_equals_plane_path_with_masks_and_other_pixel_types(dtype):
    rec = _recording(seed=15, dtype=np.float32 if dtype == np.uint16 else dtype)
    if dtype == np.uint16:
        rec = po.Recording(images=(np.asarray(rec.images) * 65535).astype(np.uint16), rotation=rec.rotation,
                           translation=rec.translation, fx=rec.fx, fy=rec.fy, cx=rec.cx, cy=rec.cy)
    alpha = np.random.default_rng(16).uniform(0.0, 1.0, size=(len(rec), H, W)).astype(np.float32)
    alpha[:, :4] = 0
    plane = po.Plane.at_distance(5.0, 0.1, -0.2)
    for a in (None, alpha):
        _assert_cpu_equals_plane(rec, plane, 2, alpha=a)
        _assert_cpu_equals_plane(rec, plane, _views(rec)[2], alpha=a)


def test_cpu_kernel_focal_stack_and_integrate_arrays():
    rec = _recording(seed=17)
    distances = [3.0, 4.5, 9.0]
    got = po.focal_stack(rec, distances, 1, method="cpu")
    want = po.focal_stack(rec, distances, 1, method="plane")
    for k, d in enumerate(distances):
        one, _, _ = _assert_cpu_equals_plane(rec, po.Plane.at_distance(d), 1)
        np.testing.assert_array_equal(np.asarray(got.weight[k]), np.asarray(one.weight))
        # The kernel is the same; its plane maps come from one batched XLA program for the stack and one per
        # layer alone. On the CPU those agree to the bit; on a GPU they differ by a few ulps (H100: <= 5.4e-7
        # relative, the same hits), so the values agree to float32 rounding, not bit for bit.
        np.testing.assert_allclose(np.asarray(got.image[k]), np.asarray(one.image), rtol=TRANSFORM_F32, atol=0)
    assert got.image.shape == want.image.shape
    plane = po.Plane.at_distance(4.0, 0.1)
    arrays = po.integrate_arrays(jnp.asarray(rec.images), rec.cameras(), rec.camera(1), plane, method="cpu")
    one = po.integrate(rec, plane, 1, method="cpu")
    np.testing.assert_array_equal(np.asarray(arrays.weight), np.asarray(one.weight))
    np.testing.assert_array_equal(np.asarray(arrays.image), np.asarray(one.image))


@pytest.mark.parametrize("kind", ["cylinder", "half-sphere", "sphere"])
def test_cpu_kernel_equals_points_path_on_curved_surfaces(kind):
    from peeropt._integrate import api as _integrate

    rec = _recording(seed=20)
    surf = {"cylinder": po.Cylinder(jnp.array([0.0, 0.0, 7.0]), jnp.array([0.0, 1.0, 0.2]), jnp.float32(2.5)),
            "half-sphere": po.HalfSphere.create(5.0, sx=4.0, sy=3.0, sz=1.5, rx=0.1, ry=-0.1),
            "sphere": po.Sphere(jnp.array([0.0, 0.0, 8.0]), jnp.float32(3.0))}[kind]
    alpha = np.random.default_rng(21).uniform(0.0, 1.0, size=(len(rec), H, W)).astype(np.float32)
    for view in _views(rec):
        for a in (None, alpha):
            got = po.integrate(rec, surf, view, alpha=a, method="cpu")
            want = po.integrate(rec, surf, view, alpha=a, method="points")
            wg, ww = np.asarray(got.weight), np.asarray(want.weight)
            # Coverage as the points path finds it, up to samples within rounding of a border (see CPU_REL).
            same = np.isclose(wg, ww, rtol=0, atol=CPU_REL)
            assert same.mean() >= 0.99 and (ww > 0).mean() > 0.3
            ig, iw = np.asarray(got.image) * wg[..., None], np.asarray(want.image) * ww[..., None]
            np.testing.assert_allclose(ig[same], iw[same], rtol=CPU_REL, atol=CPU_REL * float(np.abs(iw).max()))
    stack = po.stack_surfaces([surf, surf])
    cam = _integrate.resolve_view(rec, 2)
    one = po.integrate(rec, surf, 2, method="cpu")
    both = _integrate._integrate_cpu(rec.images, rec.cameras(), cam, stack, None)
    # A batch of surfaces computes its points under vmap, which may round border samples otherwise.
    assert np.mean(np.asarray(both.weight[1]) == np.asarray(one.weight)) >= 0.98


def test_auto_takes_the_cpu_kernel_for_concrete_calls_only(monkeypatch):
    from peeropt._integrate import api as _integrate

    if jax.default_backend() != "cpu":
        pytest.skip("the CPU kernel is the CPU backend's choice")
    calls = []
    real = _integrate._integrate_cpu
    monkeypatch.setattr(_integrate, "_integrate_cpu", lambda *a, **k: calls.append(1) or real(*a, **k))
    rec = _recording(seed=18)
    shifted = _recording(seed=18, rotate=False, z_jitter=False)
    for r in (rec, shifted):
        po.integrate(r, po.Plane.at_distance(4.0), 2)
    po.integrate(rec, po.HalfSphere.create(5.0, sx=4.0, sy=3.0, sz=1.5), 2)
    po.focal_stack(rec, [3.0, 5.0], 2)
    assert len(calls) == 4
    # Differentiated: traced surface parameters keep the XLA paths.
    jax.grad(lambda d: po.integrate(rec, po.Plane.at_distance(d), 2).image.mean())(jnp.float32(4.0))
    assert len(calls) == 4
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda d: po.integrate(rec, po.Plane.at_distance(d), 2, method="cpu").image)(jnp.float32(4.0))


def test_cpu_shift_kernel_equals_shift_path():
    """Translations take the gather-free CPU kernel, with the "shift" path's arithmetic: the same coverage,
    including samples exactly on the image borders (integer shifts) and cameras that see nothing."""
    f = 30.0
    n = 5
    t = np.zeros((n, 3))
    t[:, 0] = np.array([-60, -2, 0, 3.25, 45]) * 4.0 / f
    t[:, 1] = np.array([0, 1, 0, -5.5, 0]) * 4.0 / f
    rng = np.random.default_rng(19)
    for images in (rng.integers(0, 256, size=(n, H, W, 3), dtype=np.uint8),
                   rng.uniform(0, 1, size=(n, H, W, 1)).astype(np.float32)):
        rec = po.Recording(images=images, rotation=np.tile(np.eye(3), (n, 1, 1)), translation=t, fx=f, fy=f,
                           cx=(W - 1) / 2, cy=(H - 1) / 2)
        alpha = rng.uniform(0.0, 1.0, size=(n, H, W)).astype(np.float32)
        for a in (None, alpha):
            for view in (2, 0):
                assert choose_method(rec, po.Plane.at_distance(4.0), rec.camera(view)) == "shift"
                got = po.integrate(rec, po.Plane.at_distance(4.0), view, alpha=a, method="cpu")
                want = po.integrate(rec, po.Plane.at_distance(4.0), view, alpha=a, method="shift")
                np.testing.assert_allclose(np.asarray(got.weight), np.asarray(want.weight), rtol=0, atol=CPU_REL)
                scale = float(np.abs(np.asarray(want.image)).max())
                np.testing.assert_allclose(np.asarray(got.image), np.asarray(want.image), rtol=CPU_REL,
                                           atol=CPU_REL * scale)


def _numba_features(env: dict) -> str:
    """numba's code-generation features after the CPU kernels' module is imported in a fresh process."""
    import os
    import subprocess
    import sys

    code = ("import peeropt._integrate.cpu, numba; from numba.core import codegen; "
            "print(numba.config.CPU_FEATURES or 'host:' + codegen.get_host_cpu_features())")
    full = {k: v for k, v in os.environ.items() if not k.startswith(("NUMBA_CPU", "PEEROPT_NUMBA"))}
    out = subprocess.run([sys.executable, "-c", code], env={**full, **env}, capture_output=True, text=True,
                         check=True)
    return out.stdout.strip().splitlines()[-1]


def test_numba_kernels_use_wide_vectors_on_avx512_unless_told_otherwise():
    pytest.importorskip("numba")
    from peeropt._integrate.numba_target import AVX512

    default = _numba_features({})
    host = _numba_features({"PEEROPT_NUMBA_WIDE": "0"})
    assert host.startswith("host:")  # switched off: numba's own choice
    has_avx512 = all(f"+{f}" in host.split(",") or f"host:+{f}" in host.split(",") for f in AVX512)
    if has_avx512:
        assert default == host[len("host:"):] + ",-prefer-256-bit"
    else:
        assert default == host
    # The user's own numba target is kept.
    assert _numba_features({"NUMBA_CPU_FEATURES": "+avx2,+fma"}) == "+avx2,+fma"


def test_cpu_kernel_rows_inside_the_image_take_the_shortcut_with_the_same_sums():
    from peeropt._integrate import cpu as _cpu

    rec = _recording(seed=21)
    # A view wider than two kernel tiles whose rows run off the images on both sides: in each image some tile
    # rows land wholly inside (the coordinate pass without coverage tests) and some do not.
    view = po.view_camera(po.Pose(po.rotation_xyz(0.01, 0.02, 0.0), jnp.array([0.05, 0.0, 0.0])),
                          2 * _cpu.TILE + 45, 9, fov_deg=66.0)
    plane = po.Plane.at_distance(6.0)
    out, maps, hit = _assert_cpu_equals_plane(rec, plane, view)
    lo, wv = 0.01, view.intrinsics.width
    kinds = set()
    for m in np.asarray(maps, np.float64):
        for r in range(hit.shape[0]):
            for c0 in range(0, wv, _cpu.TILE):
                ends = np.array([[c0, r, 1.0], [min(wv, c0 + _cpu.TILE) - 1, r, 1.0]]) @ m.T
                u, v = ends[:, 0] / ends[:, 2], ends[:, 1] / ends[:, 2]
                kinds.add(bool(np.all(ends[:, 2:] > 0) and np.all((u >= lo) & (u <= W - 1 - lo))
                               and np.all((v >= lo) & (v <= H - 1 - lo))))
    assert kinds == {True, False}
    assert 0 < (np.asarray(out.weight) > 0).mean() < 1


def _packed_source(images, alpha):
    """The CPU kernels' source of packed int32 words (one pixel per word, channel c in bits 8c), made here."""
    from peeropt._integrate import cpu as _cpu

    n, h, w, c = images.shape
    words = np.zeros((n, h * w), np.uint32)
    for k in range(c):
        words |= images[..., k].reshape(n, h * w).astype(np.uint32) << np.uint32(8 * k)
    a = np.zeros((1, 1), np.float32) if alpha is None else alpha
    return _cpu.Source(words.view(np.int32), np.zeros((1, 1, 1), np.float32), a, True, alpha is not None, w, h,
                       np.zeros((1, 8), np.uint8), False)


@pytest.mark.parametrize("masked", [False, True])
def test_cpu_kernels_read_uint8_rgb_as_stored_with_the_sums_of_packed_words(masked):
    from peeropt._integrate import api as _integrate
    from peeropt._integrate import cpu as _cpu

    rec = _recording(n=5, seed=23)
    alpha = np.random.default_rng(3).uniform(0, 1, (5, H * W)).astype(np.float32) if masked else None
    raw = _cpu.source(rec.images, alpha)
    assert raw.raw and np.shares_memory(raw.rgb, rec.images)  # no copy of the pixels
    packed = _packed_source(rec.images, alpha)
    cam = _integrate.resolve_view(rec, _views(rec)[2])
    plane = po.Plane.at_distance(5.0, 0.1, -0.05)
    maps, hit = (np.asarray(x) for x in _integrate._plane_inputs(rec.cameras(), cam, plane))
    got = _cpu.plane_sums(raw, 3, maps, hit)
    assert got[3].mean() > 0.3 * len(rec)
    np.testing.assert_array_equal(got, _cpu.plane_sums(packed, 3, maps, hit))
    np.testing.assert_array_equal(_cpu.shift_sums(raw, 3, maps, hit), _cpu.shift_sums(packed, 3, maps, hit))
    sphere = po.HalfSphere.create(6.0, sx=5.0, sy=4.0, sz=1.0)
    pmaps, pts, phit = (np.asarray(x) for x in _integrate._point_inputs(rec.cameras(), cam, sphere))
    np.testing.assert_array_equal(_cpu.point_sums(raw, 3, pmaps, pts, phit),
                                  _cpu.point_sums(packed, 3, pmaps, pts, phit))
    # RGBA is read as stored too (one little-endian word per pixel).
    rgba = np.concatenate([rec.images, rec.images[..., :1] // 2], axis=-1)
    src = _cpu.source(rgba, alpha)
    assert src.packed and np.shares_memory(src.words, rgba)
    np.testing.assert_array_equal(_cpu.plane_sums(src, 4, maps, hit), _cpu.plane_sums(_packed_source(rgba, alpha), 4,
                                                                                      maps, hit))


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_device_copy_of_uint8_images_holds_the_packed_words_of_every_image(channels):
    # The XLA and Pallas samplers' copy of uint8 pixels is packed on the device a block of images at a time; the
    # last block overlaps the one before it when the block does not divide N. Every image's words must be its
    # own, whatever the block, N and channel count (a block written at a clamped offset would repeat images).
    from peeropt._integrate import api as _integrate

    images = np.random.default_rng(channels).integers(0, 256, size=(11, H, W, channels), dtype=np.uint8)
    want = _packed_source(images, None).words
    for block in (1, 4, 8, 11, 16):
        got = np.asarray(_integrate._pack_to_device(images, block=block))
        assert got.dtype == np.int32 and got.shape == (11, H * W)
        np.testing.assert_array_equal(got, want, err_msg=f"block {block}")


def test_cpu_kernels_sample_the_last_pixels_of_the_last_rgb_image():
    # The kernels load two RGB pixels in eight bytes; at the very end of the images those loads are kept
    # inside the array. A view that is the last image's own camera samples every pixel of it exactly, its
    # bottom-right corner too, and with one image nothing follows it in memory.
    rec = _recording(n=3, seed=24, rotate=False, z_jitter=False)
    one = rec.subset([2])
    for method in ("cpu", "plane"):
        out = po.integrate(one, po.Plane.at_distance(4.0), 0, method=method)
        image, weight = np.asarray(out.image), np.asarray(out.weight)
        assert weight[-1, -1] == 1 and weight[-1].mean() > 0.9  # (pixels on the hull's border may round out)
        np.testing.assert_allclose(image[-1][weight[-1] > 0], one.images[0, -1][weight[-1] > 0], atol=1e-3)


def test_cpu_integrals_make_no_copy_of_the_images():
    # On the CPU the kernels read the recording's own arrays: neither an integral nor a focal stack may leave
    # the packed device copy behind (it took 1.33 x the memory of RGB images, 4 x of grey ones).
    from peeropt._integrate import api as _integrate

    if jax.default_backend() != "cpu":
        pytest.skip("the CPU kernels are the CPU backend's choice")
    for channels in (3, 1):
        rec = _recording(n=4, seed=25, channels=channels)
        po.integrate(rec, po.Plane.at_distance(4.0), 1)
        po.focal_stack(rec, [3.0, 5.0], 1)
        assert rec not in _integrate._DEVICE_CACHE
        po.integrate(rec, po.Plane.at_distance(4.0), 1, method="plane")  # the XLA path packs them, and keeps it
        assert rec in _integrate._DEVICE_CACHE
