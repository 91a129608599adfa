"""The conventions of docs/conventions.md, checked with asymmetric sizes and an off-centre principal point."""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import peeropt as po

W, H = 37, 23  # H != W, odd and prime so no symmetry hides a swapped axis
K = po.Intrinsics(jnp.float32(31.0), jnp.float32(27.0), jnp.float32(12.3), jnp.float32(15.7), W, H)


def test_projection_matches_opencv_and_axes():
    pts = np.array([[0.3, -0.2, 2.0], [-1.0, 0.5, 4.0], [0.0, 0.0, 1.0]])
    uv, front = K.project(jnp.asarray(pts, jnp.float32))
    Kmat = np.asarray(K.matrix())
    cv_uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), Kmat, None)
    np.testing.assert_allclose(np.asarray(uv), cv_uv[:, 0, :], atol=1e-4)
    assert bool(front.all())
    # x right -> u grows, y down -> v grows; the optical axis hits the principal point.
    np.testing.assert_allclose(np.asarray(uv[2]), [12.3, 15.7], atol=1e-5)
    assert uv[0, 0] > 12.3 and uv[0, 1] < 15.7
    _, behind = K.project(jnp.array([[0.0, 0.0, -1.0]]))
    assert not bool(behind[0])


def test_rays_are_pixel_centres_in_row_major_layout():
    rays = np.asarray(K.rays())
    assert rays.shape == (H, W, 3)
    # rays[v, u] projects back to pixel centre (u, v): row index first.
    uv, _ = K.project(jnp.asarray(rays.reshape(-1, 3)))
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(np.asarray(uv).reshape(H, W, 2), np.stack([uu, vv], -1), atol=2e-4)


def test_fov_intrinsics_and_resizing():
    k = po.pinhole_from_fov(90.0, 40, 30)
    np.testing.assert_allclose([float(k.fx), float(k.fy), float(k.cx), float(k.cy)], [20.0, 20.0, 19.5, 14.5],
                               rtol=1e-6)
    half = k.resized(20, 15)
    # The image centre stays the image centre under the pixel-centre convention.
    np.testing.assert_allclose([float(half.cx), float(half.cy), float(half.fx)], [9.5, 7.0, 10.0], rtol=1e-6)


@settings(max_examples=12, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=6, max_size=6),
       st.lists(st.floats(-10, 10), min_size=6, max_size=6))
def test_pose_algebra(angles, ts):
    T_a_b = po.Pose(po.rotation_xyz(*angles[:3]), jnp.asarray(ts[:3], jnp.float32))
    T_b_c = po.Pose(po.rotation_xyz(*angles[3:]), jnp.asarray(ts[3:], jnp.float32))
    x = jnp.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(np.asarray(T_a_b.compose(T_b_c).apply(x)), np.asarray(T_a_b.apply(T_b_c.apply(x))),
                               atol=1e-4)
    ident = T_a_b.compose(T_a_b.inverse())
    np.testing.assert_allclose(np.asarray(ident.as_matrix()), np.eye(4), atol=1e-5)
    R = np.asarray(T_a_b.rotation, np.float64)
    from peeropt._geometry.cameras import check_rotation

    assert check_rotation(R) is None


def test_rotation_order_and_look_at():
    # Rz Ry Rx: a small x rotation applied first, then a quarter turn about z.
    R = np.asarray(po.rotation_xyz(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(po.look_at([0, 0, 0], [0, 0, 5]).rotation), np.eye(3), atol=1e-6)
    T = po.look_at([1.0, 2.0, 0.0], [1.0, 2.0, -3.0], up=(0.0, -1.0, 0.0))
    np.testing.assert_allclose(np.asarray(T.rotation[:, 2]), [0, 0, -1], atol=1e-6)  # z looks at the target
    cam = po.Camera(K, T)
    uv, front = cam.project_world(jnp.array([[1.0, 2.0, -7.0]]))
    assert bool(front[0])
    np.testing.assert_allclose(np.asarray(uv[0]), [12.3, 15.7], atol=1e-4)


def test_default_view_is_middle_image_and_integral_layout():
    from peeropt._scenes.synthetic import plane_recording

    rec, _ = plane_recording(width=W, height=H, samples=4)
    view = po.default_view(rec)
    np.testing.assert_allclose(np.asarray(view.T_world_camera.translation), rec.translation[2])
    out = po.integrate(rec, po.Plane.at_distance(4.0))
    assert out.image.shape == (H, W, 1) and out.weight.shape == (H, W)


def test_jit_and_vmap_of_projection():
    pts = jax.random.normal(jax.random.PRNGKey(0), (5, 3)) + jnp.array([[0.0, 0.0, 5.0]])
    uv, _ = K.project(pts)
    uv_j, _ = jax.jit(lambda k, p: k.project(p))(K, pts)
    uv_v, _ = jax.vmap(lambda p: K.project(p))(pts)
    np.testing.assert_allclose(np.asarray(uv), np.asarray(uv_j), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(uv), np.asarray(uv_v), rtol=1e-6)
