"""The host-side work of one `integrate` call: view cameras made once per recording and index, the analytic
visibility test of planes (it must agree with the compiled test of every ray), and the Pallas kernel's focal stack
in one launch (run by the Pallas interpreter on the CPU)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import peeropt as po
from peeropt._integrate import api as _integrate
from peeropt._integrate import pallas as _pallas
from peeropt._integrate import xla as _kernels

H, W = 19, 33


def _recording(n=4, seed=0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, size=(n, H, W, 3), dtype=np.uint8)
    angles = rng.uniform(-0.05, 0.05, size=(n, 3))
    R = np.stack([np.asarray(po.rotation_xyz(*a), np.float64) for a in angles])
    t = np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(-0.05, 0.05, (n, 1))], 1)
    return po.Recording(images=images, rotation=R, translation=t, fx=np.full(n, 25.0), fy=np.full(n, 27.5),
                        cx=np.full(n, (W - 1) / 2 + 0.6), cy=np.full(n, (H - 1) / 2 - 0.3))


def test_recorded_view_equals_recording_camera_and_is_reused():
    rec = _recording()
    for i in (0, 2, -1):
        cam = _integrate.resolve_view(rec, i)
        ref = rec.camera(i)
        for a, b in zip(jax.tree_util.tree_leaves(cam), jax.tree_util.tree_leaves(ref)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert (cam.intrinsics.width, cam.intrinsics.height) == (W, H)
        assert _integrate.resolve_view(rec, i) is cam
        K, R, c = _integrate._host_camera(cam)
        np.testing.assert_allclose(K, np.asarray(ref.intrinsics.matrix(), np.float64), rtol=1e-7)
        np.testing.assert_allclose(R, np.asarray(ref.T_world_camera.rotation, np.float64), rtol=1e-7)
        np.testing.assert_allclose(c, np.asarray(ref.T_world_camera.translation, np.float64), rtol=1e-7)
    # Another recording with the same shapes gets its own cameras.
    other = _recording(seed=5)
    np.testing.assert_raises(AssertionError, np.testing.assert_array_equal,
                             np.asarray(_integrate.resolve_view(other, 0).T_world_camera.rotation),
                             np.asarray(_integrate.resolve_view(rec, 0).T_world_camera.rotation))


def _random_plane(rng):
    if rng.uniform() < 0.5:
        n = rng.normal(size=3)
        return po.Plane(jnp.asarray(n / np.linalg.norm(n), jnp.float32), jnp.float32(rng.uniform(-3, 3)))
    z = rng.uniform(-3, 3)
    n = rng.normal(size=3) * [0.3, 0.3, 1.0]
    return po.Plane(jnp.asarray(n, jnp.float32), jnp.float32(z), frame="world")


def test_host_plane_check_never_contradicts_the_compiled_check():
    rec = _recording()
    rng = np.random.default_rng(3)
    views = [_integrate.resolve_view(rec, 1),
             po.view_camera(po.Pose(po.rotation_xyz(0.4, -0.7, 0.2), jnp.array([0.2, -0.1, 0.5])), 17, 29,
                            fov_deg=70.0)]
    positives = 0
    for _ in range(60):
        plane = _random_plane(rng)
        for view in views:
            exact = bool(_integrate._any_hit(plane, view)[0])
            host = bool(_integrate._planes_seen_on_host([jax.device_get(plane)], view)[0])
            assert not (host and not exact), (plane, view)  # the host test only ever says "seen" when it is
            positives += host
            if exact:
                po.integrate(rec, plane, view)  # seen planes integrate without an error
            else:
                with pytest.raises(po.SurfaceError, match="behind the view"):
                    po.integrate(rec, plane, view)
    assert positives > 30  # and it decides most cases without the compiled test


def test_pallas_focal_stack_in_one_launch_equals_one_launch_per_layer():
    rec = _recording(n=5, seed=2)
    src, packed, cams = _integrate._device_arrays(rec)
    view = po.view_camera(po.Pose(po.rotation_xyz(0.02, -0.03, 0.01), jnp.array([0.1, -0.05, 0.0])), 21, 14,
                          fov_deg=55.0)
    layers = [po.Plane.at_distance(d, 0.1, -0.05) for d in (2.0, 4.0, 9.0)]
    maps, hits = [], []
    for s in layers:
        _, hit = _integrate._view_points(s, view, jnp.float32)
        n, d = _integrate._view_plane(s, view, jnp.float32)
        maps.append(_kernels.plane_maps(cams, view, n, d, jnp.float32))
        hits.append(hit)
    kw = dict(channels=packed, width=W, height=H, view_width=21, view_height=14, interpret=True)
    stacked = _pallas.plane_sums(src, jnp.stack(maps), jnp.stack(hits), block=64, tile=None, **kw)
    masked = _pallas.plane_sums(src, jnp.stack(maps), jnp.stack(hits), block=64, tile=None, masked=True, **kw)
    tiled = _pallas.plane_sums(src, jnp.stack(maps), jnp.stack(hits), tile=(8, 16), unroll=3, **kw)
    # Two layers per program: the second program's spare slot (a fourth layer) must not be written.
    grouped = _pallas.plane_sums(src, jnp.stack(maps), jnp.stack(hits), tile=(8, 16), layers_per_program=2, **kw)
    for k in range(len(layers)):
        one = _pallas.plane_sums(src, maps[k], hits[k], block=64, tile=None, **kw)
        assert float(one[1].sum()) > 0
        for out in (stacked, tiled, masked, grouped):
            for a, b in zip(out[0] + (out[1],), one[0] + (one[1],)):
                np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b))
    # And the stack equals the differentiable plane path.
    ref = po.focal_stack(rec, po.stack_surfaces(layers), view, method="plane")
    image, weight = _integrate._normalise(jnp.stack(stacked[0], -1), stacked[1])
    same = np.asarray(weight) == np.asarray(ref.weight)
    assert same.mean() > 0.95
    assert np.abs(np.asarray(image) - np.asarray(ref.image))[same].max() < 2e-2


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_pallas_fixed_point_weights_stay_within_a_level_of_the_float_blend(channels):
    """`fixed=True` (8-bit weights, integer sums) against the float kernel on random uint8 pixels, the worst case
    for interpolation (neighbouring taps up to 255 apart): the coverage is the same, each mean differs by at
    most one grey level and by a tenth of one on average, and a constant image's sums are exact (the four weights
    sum to 256)."""
    rng = np.random.default_rng(channels)
    rec = _recording(n=5, seed=channels)
    images = rng.integers(0, 256, size=(5, H, W, channels), dtype=np.uint8)
    view = po.view_camera(po.Pose(po.rotation_xyz(0.02, -0.03, 0.01), jnp.array([0.1, -0.05, 0.0])), 23, 14,
                          fov_deg=55.0)
    plane = po.Plane.at_distance(4.0, 0.1, -0.05)
    _, hit = _integrate._view_points(plane, view, jnp.float32)
    n, d = _integrate._view_plane(plane, view, jnp.float32)
    for pixels, exact in ((images, False), (np.full_like(images, 201), True)):
        r = po.Recording(images=pixels, rotation=rec.rotation, translation=rec.translation, fx=rec.fx, fy=rec.fy,
                         cx=rec.cx, cy=rec.cy)
        src, packed, cams = _integrate._device_arrays(r)
        assert packed == channels
        maps = _kernels.plane_maps(cams, view, n, d, jnp.float32)
        kw = dict(channels=packed, width=W, height=H, view_width=23, view_height=14, interpret=True)
        fl = _pallas.plane_sums(src, maps, hit, tile=(8, 16), **kw)
        fx = _pallas.plane_sums(src, maps, hit, tile=(8, 16), fixed=True, **kw)
        np.testing.assert_array_equal(np.asarray(fx[1]), np.asarray(fl[1]))
        count = np.asarray(fl[1])
        assert (count >= 3).mean() > 0.5
        for a, b in zip(fx[0], fl[0]):
            if exact:
                np.testing.assert_array_equal(np.asarray(a), 201.0 * count)
            per_sample = np.abs(np.asarray(a) - np.asarray(b))[count > 0] / count[count > 0]
            assert per_sample.max() <= 1.0, per_sample.max()
            assert per_sample.mean() <= 0.1, per_sample.mean()
    with pytest.raises(ValueError, match="fixed=True"):
        _pallas.plane_sums(src, maps, hit, fixed=True, ablate=("unpack",), **kw)


def _flat_recording(n, channels, seed, offsets_px=None):
    """Parallel cameras moved in x and y (pure translations of the view on fronto-parallel planes); with
    `offsets_px`, integer disparities at 4 m, some of them beyond the image."""
    rng = np.random.default_rng(seed)
    f = 25.0
    if offsets_px is None:
        t = np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), np.zeros((n, 1))], 1)
    else:
        t = np.zeros((n, 3))
        t[:, :2] = np.asarray(offsets_px, np.float64) * 4.0 / f
    images = rng.integers(0, 256, size=(n, H, W, channels), dtype=np.uint8)
    return po.Recording(images=images, rotation=np.tile(np.eye(3), (n, 1, 1)), translation=t, fx=f, fy=f,
                        cx=(W - 1) / 2, cy=(H - 1) / 2)


@pytest.mark.parametrize("channels", [1, 3])
def test_pallas_shift_kernel_equals_the_xla_shift_path(channels):
    """`shift=True` (one offset and one set of weights per image) gives the coverage and the float sums of
    `xla.accumulate_shift` for sub-pixel and integer offsets, samples on the last row and column, cameras that
    see nothing of the view, every launch shape and a focal stack; with `fixed=True` the coverage is the same
    and each mean within a grey level."""
    recs = [_flat_recording(6, channels, 7 + channels),
            _flat_recording(5, channels, 8, offsets_px=[(-60, 0), (-2, 1), (0, 0), (3, -5), (45, 0)])]
    views = [((2, 4.0), (0, 4.0), (5, 2.5)), ((2, 4.0), (1, 4.0), (3, 2.5))]
    for rec, rec_views in zip(recs, views):
        src, packed, cams = _integrate._device_arrays(rec)
        for view_index, dist in rec_views:
            view = _integrate.resolve_view(rec, view_index)
            plane = po.Plane.at_distance(dist)
            assert _integrate._is_shift(rec, plane, view)
            _, hit = _integrate._view_points(plane, view, jnp.float32)
            n, d = _integrate._view_plane(plane, view, jnp.float32)
            maps = _kernels.plane_maps(cams, view, n, d, jnp.float32)
            ref = _kernels.accumulate_shift(src, packed, maps, hit, W, H, None, jnp.float32)
            kw = dict(channels=packed, width=W, height=H, view_width=W, view_height=H, shift=True, interpret=True)
            for opts in (dict(tile=(8, 16)), dict(tile=None, block=64, unroll=3), dict(tile=(8, 16), masked=True)):
                got = _pallas.plane_sums(src, maps, hit, **opts, **kw)
                np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(ref[1]))
                for a, b in zip(got[0], ref[0]):
                    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-3)
            fx = _pallas.plane_sums(src, maps, hit, tile=(8, 16), fixed=True, **kw)
            count = np.asarray(ref[1])
            np.testing.assert_array_equal(np.asarray(fx[1]), count)
            assert (count >= 2).mean() > 0.2
            for a, b in zip(fx[0], ref[0]):
                assert (np.abs(np.asarray(a) - np.asarray(b))[count > 0] / count[count > 0]).max() <= 1.0
    # A stack of layers in one launch, each layer its own offsets.
    rec = recs[0]
    src, packed, cams = _integrate._device_arrays(rec)
    view = _integrate.resolve_view(rec, 2)
    layers = [po.Plane.at_distance(d) for d in (2.0, 3.0, 7.0)]
    maps = [_kernels.plane_maps(cams, view, *_integrate._view_plane(s, view, jnp.float32), jnp.float32)
            for s in layers]
    hits = [_integrate._view_points(s, view, jnp.float32)[1] for s in layers]
    kw = dict(channels=packed, width=W, height=H, view_width=W, view_height=H, interpret=True)
    stack = _pallas.plane_sums(src, jnp.stack(maps), jnp.stack(hits), tile=(8, 16), shift=True, **kw)
    for k in range(len(layers)):
        ref = _kernels.accumulate_shift(src, packed, maps[k], hits[k], W, H, None, jnp.float32)
        np.testing.assert_array_equal(np.asarray(stack[1][k]), np.asarray(ref[1]))
        for a, b in zip(stack[0], ref[0]):
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b), rtol=0, atol=1e-3)


def _translation_error_px(rec, surface, view):
    """The definition `_is_shift` tests, from `xla.plane_maps_np` one image and layer at a time: the largest
    deviation (pixels) of the view's corners, edge midpoints and centre from a translation, inf where one lies
    behind a camera."""
    K = _kernels.pinhole_np(rec.fx, rec.fy, rec.cx, rec.cy)
    Kv, Rv, cv = _integrate._host_camera(view)
    w, h = view.intrinsics.width, view.intrinsics.height
    us, vs = np.meshgrid([0.0, (w - 1) / 2, w - 1.0], [0.0, (h - 1) / 2, h - 1.0])
    p = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)])
    worst = 0.0
    for layer in _integrate._host_layers(surface):
        n, d = np.asarray(layer.normal, np.float64), float(layer.offset)
        if layer.frame == "world":
            n, d = n @ Rv, d - float(n @ cv)
        for m in _kernels.plane_maps_np(K, rec.rotation, rec.translation, Kv, Rv, cv, n, d):
            q = m @ p
            if np.any(q[3] <= 0) or np.any(q[2] <= 0):
                return np.inf
            tx, ty = m[0, 2] / m[2, 2], m[1, 2] / m[2, 2]
            worst = max(worst, np.abs(q[0] / q[2] - p[0] - tx).max(), np.abs(q[1] / q[2] - p[1] - ty).max())
    return worst


def test_is_shift_tests_every_image_and_layer_at_once_as_the_plane_maps_define_it():
    """Random recordings (parallel or turned cameras, depth offsets, unequal focal lengths), planes (fronto-
    parallel, tilted, world, behind the view, stacks) and views (recorded, or a camera of other intrinsics)."""
    rng = np.random.default_rng(5)
    shifts = 0
    for _ in range(60):
        n = int(rng.integers(2, 7))
        f = float(rng.uniform(20, 200))
        angles = rng.uniform(-0.05, 0.05, (n, 3)) * (rng.random() < 0.3)
        R = np.stack([np.asarray(po.rotation_xyz(*a), np.float64) for a in angles])
        t = np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(-0.1, 0.1, (n, 1)) * (rng.random() < 0.3)], 1)
        rec = po.Recording(images=np.zeros((n, 12, 17, 3), np.uint8), rotation=R, translation=t, fx=f,
                           fy=f * (1.1 if rng.random() < 0.2 else 1.0), cx=8.0, cy=5.5)
        surface = [po.Plane.at_distance(float(rng.uniform(-2, 10))),
                   po.Plane.at_distance(float(rng.uniform(1, 10)), float(rng.uniform(-0.01, 0.01)), 0.0),
                   po.Plane.world_z(float(rng.uniform(-3, 10))),
                   po.stack_surfaces([po.Plane.at_distance(float(x)) for x in rng.uniform(0.5, 10, 3)])][
            int(rng.integers(0, 4))]
        other = po.view_camera(po.Pose(jnp.asarray(R[0], jnp.float32), jnp.zeros(3)), 17, 12, fov_deg=50.0)
        for view in (_integrate.resolve_view(rec, int(rng.integers(0, n))), other):
            err = _translation_error_px(rec, surface, view)
            assert not 0.5e-4 < err < 2e-4  # no case at the tolerance, where rounding could decide
            assert _integrate._is_shift(rec, surface, view) == (err <= 1e-4)
            shifts += err <= 1e-4
    assert 10 <= shifts <= 100


def test_pallas_kernel_refuses_recordings_beyond_its_int32_indices():
    """1,900 images of 1080 x 1080 (8.9 GB packed, within an 80 GB card) would wrap the kernel's int32 pixel
    indices: refused at trace time (no memory is allocated here), and `available` leaves such calls to XLA."""
    n, s = 1900, 1080
    src = jax.ShapeDtypeStruct((n, s * s), jnp.int32)
    maps = jax.ShapeDtypeStruct((n, 4, 3), jnp.float32)
    hit = jax.ShapeDtypeStruct((s, s), jnp.bool_)
    with pytest.raises(ValueError, match="int32"):
        jax.eval_shape(lambda a, m, h: _pallas.plane_sums(a, m, h, channels=3, width=s, height=s, view_width=s,
                                                          view_height=s, interpret=True), src, maps, hit)
    small = jax.ShapeDtypeStruct((300, s * s), jnp.int32)
    out = jax.eval_shape(lambda a, m, h: _pallas.plane_sums(a, m, h, channels=3, width=s, height=s, view_width=s,
                                                            view_height=s, interpret=True),
                         small, jax.ShapeDtypeStruct((300, 4, 3), jnp.float32), hit)
    assert out[1].shape == (s, s)
    assert n * s * s > _pallas.MAX_WORDS >= 300 * s * s
