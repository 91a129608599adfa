"""The integrator: focused planes integrate back to their texture, unfocused ones blur by the predicted disparity."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tolerances import EXACT_F32, FOCUSED_REL, GRAD_REL, TRANSFORM_F32

import peeropt as po
from peeropt._scenes.synthetic import bars_occluder, plane_recording, random_texture, render_plane, smooth_texture

W, H = 96, 64  # deliberately H != W
DIST = 4.0


def _f(width=W, fov=50.0):
    return (width / 2) / math.tan(math.radians(fov) / 2)


def _integer_disparity_recording(texture, samples=7, step_px=2, vertical=False):
    """Cameras spaced so that the plane at DIST shifts by exactly `step_px` pixels between neighbours."""
    f = _f()
    baseline = step_px * DIST / f
    return plane_recording(width=W, height=H, samples=samples, aperture=baseline * (samples - 1), distance=DIST,
                           texture=texture, vertical=vertical)[0]


def _view_truth(rec, texture, view_index):
    """The texture seen exactly from the view camera."""
    img, _ = render_plane(rec.rotation[view_index], rec.translation[view_index], float(rec.fx[0]), W, H, DIST,
                          texture)
    return img


@pytest.mark.parametrize("vertical", [False, True])
def test_focused_plane_integer_shifts_is_exact(vertical):
    tex = random_texture(seed=3, cell=0.013)
    rec = _integer_disparity_recording(tex, vertical=vertical)
    out = po.integrate(rec, po.Plane.at_distance(DIST))
    truth = _view_truth(rec, tex, len(rec) // 2)
    full = np.asarray(out.weight) == len(rec)
    assert full.mean() > 0.7
    err = np.abs(np.asarray(out.image[..., 0]) - truth)[full]
    assert err.max() < EXACT_F32, err.max()


def test_focused_plane_general_homographies_recovers_texture():
    rec, _ = plane_recording(width=W, height=H, samples=9, aperture=0.3, distance=DIST, rotate_deg=6.0)
    out = po.integrate(rec, po.Plane.at_distance(DIST))
    truth = _view_truth(rec, smooth_texture, len(rec) // 2)
    w = np.asarray(out.weight)
    covered = w >= 1
    assert w.max() == len(rec) and covered.mean() > 0.8
    rel = np.abs(np.asarray(out.image[..., 0]) - truth)[covered] / np.abs(truth[covered])
    assert rel.max() < FOCUSED_REL, rel.max()


def test_unfocused_plane_blurs_by_predicted_disparity():
    tex = random_texture(seed=5, cell=0.011)
    samples, step = 5, 3
    rec = _integer_disparity_recording(tex, samples=samples, step_px=step)
    f = float(rec.fx[0])
    centre = len(rec) // 2
    baselines = rec.translation[:, 0] - rec.translation[centre, 0]
    # Focus where each view's disparity relative to the plane is an integer: d_i = f b_i (1/z_f - 1/z).
    z_f = 1.0 / (1.0 / DIST + 2.0 / (f * (baselines[1] - baselines[0])))
    out = po.integrate(rec, po.Plane.at_distance(z_f))
    disp = f * baselines * (1.0 / z_f - 1.0 / DIST)
    np.testing.assert_allclose(disp, np.round(disp), atol=1e-6)
    truth = _view_truth(rec, tex, centre)
    # View pixel u sees, through the plane at z_f, the point that image i shows at u + f b_i (1/z - 1/z_f)
    # relative to its own view of the true plane: the integral is the mean of the truth shifted by -d_i.
    expected = np.zeros_like(truth)
    for d in np.round(disp).astype(int):
        expected += np.roll(truth, -d, axis=1)
    expected /= samples
    full = np.asarray(out.weight) == samples
    margin = int(np.abs(disp).max()) + 1
    full[:, :margin] = full[:, -margin:] = False
    err = np.abs(np.asarray(out.image[..., 0]) - expected)[full]
    assert full.sum() > 1000 and err.max() < EXACT_F32, err.max()
    # And it is really blurred: far from the focused integral.
    assert np.abs(np.asarray(out.image[..., 0]) - truth)[full].mean() > 0.05


def test_world_and_view_frames_agree():
    rec, _ = plane_recording(width=W, height=H, samples=5, aperture=0.2, distance=DIST, rotate_deg=3.0)
    view = 1  # an off-centre, rotated view
    a = po.integrate(rec, po.Plane.world_z(DIST), view)
    # The same world plane expressed in that view's frame: n_view = R^T n_world, offset' = offset - n.c.
    R, c = rec.rotation[view], rec.translation[view]
    n_view = R.T @ np.array([0.0, 0.0, 1.0])
    b = po.integrate(rec, po.Plane(jnp.asarray(n_view, jnp.float32), jnp.float32(DIST - c[2])), view)
    # Points that project exactly onto an image border may fall either side by rounding.
    same = np.asarray(a.weight) == np.asarray(b.weight)
    assert same.mean() > 0.97
    np.testing.assert_allclose(np.asarray(a.image)[same], np.asarray(b.image)[same], atol=1e-4)


def test_uncovered_pixels_have_zero_weight_and_no_nan():
    rec, _ = plane_recording(width=W, height=H, samples=3, aperture=0.2, distance=DIST)
    # A wide virtual camera sees far beyond the images.
    view = po.view_camera(po.Pose.identity(), 120, 80, fov_deg=110.0)
    out = po.integrate(rec, po.Plane.at_distance(DIST), view)
    img, w = np.asarray(out.image), np.asarray(out.weight)
    assert np.all(np.isfinite(img)) and (w == 0).any() and (w == 3).any()
    assert np.all(img[w == 0] == 0)
    assert set(np.unique(w)) <= {0.0, 1.0, 2.0, 3.0}


def test_surface_behind_camera_raises():
    rec, _ = plane_recording(width=W, height=H, samples=3)
    with pytest.raises(po.SurfaceError, match="behind the view"):
        po.integrate(rec, po.Plane.at_distance(-2.0))
    with pytest.raises(po.SurfaceError, match="radius"):
        po.integrate(rec, po.Sphere(jnp.zeros(3), jnp.float32(-1.0)))


def test_alpha_masks_drop_occluders():
    occ = (2.0, bars_occluder(width=0.04, spacing=0.15), 0.0)
    rec, occluded = plane_recording(width=W, height=H, samples=9, aperture=0.4, distance=DIST, occluder=occ,
                                    texture=smooth_texture)
    truth = _view_truth(rec, smooth_texture, len(rec) // 2)
    plain = po.integrate(rec, po.Plane.at_distance(DIST))
    # Dilate the true occluder masks by one pixel so bilinear taps never touch an occluder pixel.
    from scipy.ndimage import binary_dilation

    alpha = np.stack([~binary_dilation(o, iterations=1) for o in occluded]).astype(np.float32)
    masked = po.integrate(rec, po.Plane.at_distance(DIST), alpha=alpha)
    cov = np.asarray(masked.weight) >= 1
    err_masked = np.abs(np.asarray(masked.image[..., 0]) - truth)[cov]
    err_plain = np.abs(np.asarray(plain.image[..., 0]) - truth)[cov]
    # Interior pixels (away from mask edges) are occluder-free averages of bilinear samples.
    assert np.median(err_masked) < 2e-3 and np.median(err_plain) > 10 * np.median(err_masked)
    assert np.asarray(masked.weight).max() <= len(rec)
    # Masks stored on the recording are used by default and can be switched off.
    with_masks = po.integrate(rec.with_masks(alpha), po.Plane.at_distance(DIST))
    np.testing.assert_allclose(np.asarray(with_masks.image), np.asarray(masked.image))
    off = po.integrate(rec.with_masks(alpha), po.Plane.at_distance(DIST), alpha=False)
    np.testing.assert_allclose(np.asarray(off.image), np.asarray(plain.image))


def test_empty_mask_is_reported():
    rec, _ = plane_recording(width=W, height=H, samples=3)
    alpha = np.ones((3, H, W), np.float32)
    alpha[1] = 0
    with pytest.raises(po.MaskError, match=r"1 \(cam01\)"):
        po.integrate(rec, po.Plane.at_distance(DIST), alpha=alpha)
    with pytest.raises(po.MaskError, match="shape"):
        po.integrate(rec, po.Plane.at_distance(DIST), alpha=alpha[:2])


def test_uint8_images_integrate_in_grey_levels():
    rec8, _ = plane_recording(width=W, height=H, samples=5, dtype=np.uint8)
    recf = po.Recording(**{**rec8.__dict__, "images": rec8.images.astype(np.float32)})
    a = po.integrate(rec8, po.Plane.at_distance(DIST))
    b = po.integrate(recf, po.Plane.at_distance(DIST))
    np.testing.assert_allclose(np.asarray(a.image), np.asarray(b.image), rtol=1e-6, atol=1e-3)
    assert float(a.image.max()) > 100  # grey levels, not [0, 1]


def test_multichannel_images_integrate_per_channel():
    rec, _ = plane_recording(width=W, height=H, samples=5, rotate_deg=2.0)
    gains = np.array([1.0, 0.5, 2.0, 0.25], np.float32)
    rec4 = po.Recording(**{**rec.__dict__, "images": rec.images * gains})
    one = po.integrate(rec, po.Plane.at_distance(DIST))
    four = po.integrate(rec4, po.Plane.at_distance(DIST))
    np.testing.assert_allclose(np.asarray(four.image), np.asarray(one.image) * gains, rtol=1e-5, atol=1e-6)


def test_eager_jit_vmap_and_focal_stack_agree():
    rec, _ = plane_recording(width=W, height=H, samples=5, aperture=0.3, rotate_deg=3.0)
    images, cams = jnp.asarray(rec.images), rec.cameras()
    view = rec.camera(2)
    dists = jnp.array([3.0, 4.0, 6.5])
    singles = [po.integrate(rec, po.Plane.at_distance(float(d))) for d in dists]
    with jax.disable_jit():
        eager = po.integrate_arrays(images, cams, view, po.Plane.at_distance(4.0))
    np.testing.assert_allclose(np.asarray(eager.image), np.asarray(singles[1].image), atol=TRANSFORM_F32)
    vm = jax.vmap(lambda d: po.integrate_arrays(images, cams, view, po.Plane.at_distance(d)))(dists)
    stack = po.focal_stack(rec, [3.0, 4.0, 6.5])
    for k, s in enumerate(singles):
        np.testing.assert_allclose(np.asarray(vm.image[k]), np.asarray(s.image), atol=TRANSFORM_F32)
        np.testing.assert_allclose(np.asarray(stack.image[k]), np.asarray(s.image), atol=TRANSFORM_F32)
        np.testing.assert_array_equal(np.asarray(stack.weight[k]), np.asarray(s.weight))
    # Chunked scans give the same integral (padding images must not count).
    chunked = po.integrate(rec, po.Plane.at_distance(4.0), chunk=3)
    np.testing.assert_allclose(np.asarray(chunked.image), np.asarray(singles[1].image), atol=TRANSFORM_F32)
    np.testing.assert_array_equal(np.asarray(chunked.weight), np.asarray(singles[1].weight))


def test_gradients_match_finite_differences_float64():
    rec, _ = plane_recording(width=48, height=32, samples=4, aperture=0.3, rotate_deg=2.0)
    with jax.enable_x64(True):
        images = jnp.asarray(rec.images, jnp.float64)
        cams = rec.cameras(jnp.float64)
        view = rec.camera(1, jnp.float64)
        target = jnp.asarray(rec.images[1, ..., 0], jnp.float64)

        def loss(d, tilt, shift):
            cams2 = po.Camera(cams.intrinsics, po.Pose(cams.T_world_camera.rotation,
                                                       cams.T_world_camera.translation.at[0, 0].add(shift)))
            out = po.integrate_arrays(images, cams2, view, po.Plane.at_distance(d, tilt, 0.0))
            return jnp.mean((out.image[..., 0] - target) ** 2 * (out.weight > 3.5))

        args = (jnp.float64(3.7), jnp.float64(0.02), jnp.float64(0.0))
        grads = jax.grad(loss, argnums=(0, 1, 2))(*args)
        eps = 1e-6
        for k in range(3):
            plus = list(args)
            minus = list(args)
            plus[k] = plus[k] + eps
            minus[k] = minus[k] - eps
            fd = (loss(*plus) - loss(*minus)) / (2 * eps)
            assert np.isfinite(float(grads[k]))
            assert abs(float(grads[k]) - float(fd)) <= GRAD_REL * max(abs(float(fd)), 1e-8) + 1e-10, (k, grads[k], fd)


@pytest.mark.parametrize("kind", ["sphere", "cylinder", "half-sphere"])
def test_curved_surfaces_focus_their_own_texture(kind):
    """Render a scene whose texture lies on the curved surface; focusing on that surface recovers it."""
    f = _f()
    if kind == "sphere":
        surf = po.Sphere(jnp.array([0.0, 0.0, 6.0]), jnp.float32(2.5))
    elif kind == "cylinder":
        surf = po.Cylinder(jnp.array([0.0, 0.0, 6.0]), jnp.array([0.0, 1.0, 0.0]), jnp.float32(2.5))
    else:
        surf = po.HalfSphere.create(3.5, sx=3.0, sy=2.0, sz=1.5, rx=0.1, ry=-0.1)
    offsets = np.linspace(-0.15, 0.15, 5)
    imgs = []
    # Exact renders: intersect each camera's rays with the surface (world = view frame here) and texture
    # the hit points with a smooth 3D texture.
    def tex3(X):
        return smooth_texture(X[..., 0] + 0.3 * X[..., 2], X[..., 1] - 0.2 * X[..., 2])

    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(uu - (W - 1) / 2) / f, (vv - (H - 1) / 2) / f, np.ones_like(uu)], -1)
    with jax.enable_x64(True):
        surf64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), surf)
        for s in offsets:
            o = np.array([s, 0.0, 0.0])
            t, hit = surf64.intersect(jnp.asarray(o), jnp.asarray(d))
            X = o + d * np.asarray(t)[..., None]
            imgs.append(np.where(np.asarray(hit), tex3(X), 0.0))
    rec = po.Recording(images=np.stack(imgs)[..., None].astype(np.float32), rotation=np.tile(np.eye(3), (5, 1, 1)),
                       translation=np.stack([[s, 0, 0] for s in offsets]), fx=f, fy=f, cx=(W - 1) / 2,
                       cy=(H - 1) / 2)
    out = po.integrate(rec, surf)
    w = np.asarray(out.weight)
    full = w == 5
    truth = imgs[2]
    assert full.mean() > 0.5
    rel = np.abs(np.asarray(out.image[..., 0]) - truth)[full] / np.abs(truth[full])
    # Curved surfaces foreshorten the texture, so bilinear error is larger than on a fronto-parallel plane.
    assert np.percentile(rel, 99) < 5 * FOCUSED_REL, np.percentile(rel, 99)
    # A plane at the wrong depth is clearly worse.
    wrong = po.integrate(rec, po.Plane.at_distance(9.0))
    relw = np.abs(np.asarray(wrong.image[..., 0]) - truth)[full] / np.abs(truth[full])
    assert np.median(relw) > 20 * np.median(rel)


def test_pinhole_view():
    rec, _ = plane_recording(width=W, height=H, samples=5, aperture=0.3)
    same = po.pinhole_view(rec, 3)
    np.testing.assert_array_equal(np.asarray(same.image), rec.images[3])
    # Reprojected to the centre view through the true plane, image 3 matches the centre image where covered.
    rep = po.pinhole_view(rec, 3, view=2, surface=po.Plane.at_distance(DIST))
    cov = np.asarray(rep.weight) > 0
    err = np.abs(np.asarray(rep.image[..., 0]) - rec.images[2, ..., 0])[cov]
    assert cov.mean() > 0.7 and np.median(err) < 2e-3
    with pytest.raises(po.SurfaceError):
        po.pinhole_view(rec, 3, view=2)
