"""Peering motion generators: geometry, symmetry, timing, and no mujoco dependency."""

import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from peeropt._geometry.cameras import Pose
from peeropt._geometry.motions import (
    Motion,
    axial_rotation,
    diagonal_shift,
    horizontal_shift,
    lissajous,
    motion_by_name,
    ordered_points,
    polyline,
    vertical_shift,
)

ATOL = 1e-6  # float32 poses of centimetre-scale motions


def _is_rotation(R):
    R = np.asarray(R, np.float64)
    eye = np.broadcast_to(np.eye(3), R.shape)
    orthonormal = np.abs(R @ np.swapaxes(R, -1, -2) - eye).max() < 1e-5
    return orthonormal and np.allclose(np.linalg.det(R), 1, atol=1e-5)


@pytest.mark.parametrize("samples", [1, 2, 7, 8, 31])
def test_horizontal_endpoints_and_centre(samples):
    m = horizontal_shift(0.3, samples)
    off = np.asarray(m.offsets)
    assert off.shape == (samples, 2)
    assert m.T_start_camera.batch_shape == (samples,)
    np.testing.assert_allclose(off[:, 1], 0.0, atol=ATOL)
    if samples > 1:
        np.testing.assert_allclose([off[0, 0], off[-1, 0]], [-0.15, 0.15], atol=ATOL)
        np.testing.assert_allclose(np.diff(off[:, 0]), 0.3 / (samples - 1), atol=1e-6)
    # The middle sample is the one nearest the centre.
    assert np.argmin(np.abs(off[:, 0])) in (samples // 2, samples // 2 - 1)
    assert abs(off[samples // 2, 0]) <= 0.15 / max(samples - 1, 1) + ATOL
    np.testing.assert_allclose(off, np.asarray(m.T_start_camera.translation[:, :2]), atol=ATOL)
    eye = np.broadcast_to(np.eye(3), (samples, 3, 3))
    np.testing.assert_allclose(np.asarray(m.T_start_camera.rotation), eye)


def test_vertical_and_diagonal_directions():
    v = np.asarray(vertical_shift(0.2, 5).offsets)
    np.testing.assert_allclose(v[:, 0], 0.0, atol=ATOL)
    np.testing.assert_allclose(v[:, 1], [-0.1, -0.05, 0.0, 0.05, 0.1], atol=ATOL)
    d = np.asarray(diagonal_shift(0.2, 5, angle_deg=30).offsets)
    np.testing.assert_allclose(d[-1], [0.1 * math.cos(math.pi / 6), 0.1 * math.sin(math.pi / 6)], atol=ATOL)
    np.testing.assert_allclose(np.linalg.norm(d[-1] - d[0]), 0.2, atol=ATOL)
    # angle 0 and 90 degrees are the horizontal and vertical shifts.
    np.testing.assert_allclose(diagonal_shift(0.2, 5, angle_deg=90).offsets, v, atol=ATOL)


def test_axial_rotation_arc_chord_and_pivot():
    d, A, n = 0.4, 0.3, 9
    m = axial_rotation(A, n, pivot_distance=d)
    T = m.T_start_camera
    c = np.asarray(T.translation, np.float64)
    R = np.asarray(T.rotation, np.float64)
    assert _is_rotation(R)
    # The chord between the end samples is the aperture; every centre is d from the pivot behind the camera.
    np.testing.assert_allclose(np.linalg.norm(c[-1] - c[0]), A, atol=1e-6)
    pivot = np.array([0.0, 0.0, -d])
    np.testing.assert_allclose(np.linalg.norm(c - pivot, axis=1), d, atol=1e-6)
    np.testing.assert_allclose(c[:, 1], 0.0, atol=ATOL)
    # The camera turns with the arc: the pivot lies straight behind every camera (at depth -d on its axis).
    pivot_in_cam = np.einsum("nji,nj->ni", R, pivot - c)
    np.testing.assert_allclose(pivot_in_cam, np.broadcast_to([0, 0, -d], (n, 3)), atol=1e-6)
    # Middle sample is the centre pose; yaw about camera y (vertical): y axis unchanged.
    np.testing.assert_allclose(R[n // 2], np.eye(3), atol=ATOL)
    np.testing.assert_allclose(R[:, :, 1], np.broadcast_to([0, 1, 0], (n, 3)), atol=ATOL)
    with pytest.raises(ValueError, match="longest chord"):
        axial_rotation(1.0, 5, pivot_distance=0.4)


def test_times_duration_and_frame_rate():
    m = horizontal_shift(0.1, 31)
    np.testing.assert_allclose(m.times[-1], 1.0, rtol=1e-6)  # 30 Hz default
    np.testing.assert_allclose(np.diff(np.asarray(m.times)), 1 / 30, rtol=1e-4)
    m = horizontal_shift(0.1, 11, duration=2.0)
    np.testing.assert_allclose(np.asarray(m.times), np.linspace(0, 2, 11), rtol=1e-6)
    m = horizontal_shift(0.1, 11, frame_rate=10.0)
    assert abs(m.duration - 1.0) < 1e-6
    assert abs(m.retimed(3.0).duration - 3.0) < 1e-6
    with pytest.raises(ValueError, match="not both"):
        horizontal_shift(0.1, 11, frame_rate=10.0, duration=1.0)


def test_polyline_uniform_arc_length():
    pts = [[0.0, 0.0], [0.1, 0.0], [0.1, 0.3]]  # lengths 0.1 and 0.3
    m = polyline(pts, 9)
    off = np.asarray(m.offsets, np.float64)
    np.testing.assert_allclose(off[0], pts[0], atol=ATOL)
    np.testing.assert_allclose(off[-1], pts[-1], atol=ATOL)
    step = np.linalg.norm(np.diff(off, axis=0), axis=1)
    # Steps are equal except the one cutting the corner (sample 2 lands exactly on the corner here).
    np.testing.assert_allclose(off[2], [0.1, 0.0], atol=1e-6)
    np.testing.assert_allclose(step, 0.05, atol=1e-6)
    closed = np.asarray(polyline([[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1]], 8, closed=True).offsets)
    np.testing.assert_allclose(np.linalg.norm(np.diff(closed, axis=0), axis=1), 0.05, atol=1e-6)


def test_lissajous_figure_eight():
    n = 64
    m = lissajous(0.3, 0.1, n)
    off = np.asarray(m.offsets, np.float64)
    np.testing.assert_allclose(off[n // 2], [0.0, 0.0], atol=2e-3)  # the crossing point, within one fine step
    np.testing.assert_allclose(off[:, 0].max() - off[:, 0].min(), 0.3, atol=1e-3)
    np.testing.assert_allclose(off[:, 1].max() - off[:, 1].min(), 0.1, atol=1e-3)
    # Figure eight: the curve returns to the centre once more, half a period away.
    assert np.linalg.norm(off[0]) < 0.02


def test_ordered_points_and_errors():
    pts = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]])
    m = ordered_points(pts, [2, 0, 1, 0], duration=1.5)
    np.testing.assert_allclose(np.asarray(m.offsets), pts[[2, 0, 1, 0]], atol=ATOL)
    assert m.samples == 4 and abs(m.duration - 1.5) < 1e-6
    with pytest.raises(ValueError, match=r"order\[1\] = 5"):
        ordered_points(pts, [0, 5])
    with pytest.raises(ValueError, match="shape"):
        polyline([1.0, 2.0], 5)
    with pytest.raises(ValueError, match="unknown motion"):
        motion_by_name("spiral", 0.1, 5)


def test_motion_by_name_and_world_poses():
    for name in ("horizontal", "vertical", "diagonal", "rotation"):
        m = motion_by_name(name, 0.2, 7)
        assert isinstance(m, Motion) and m.name == name and m.samples == 7
    # In the world: the centre sample is the given start pose.
    R = np.asarray(Pose(jnp.eye(3), jnp.zeros(3)).rotation)
    T_world_start = Pose(jnp.asarray(R[[1, 2, 0]]), jnp.array([1.0, 2.0, 3.0]))
    m = motion_by_name("rotation", 0.2, 7)
    T_world_camera = m.in_world(T_world_start)
    np.testing.assert_allclose(T_world_camera[3].as_matrix(), T_world_start.as_matrix(), atol=1e-6)
    assert _is_rotation(T_world_camera.rotation)


def test_motion_is_a_pytree_under_jit_and_vmap():
    m = horizontal_shift(0.2, 5)
    shifted = jax.jit(lambda mo: mo.offsets + 1.0)(m)
    np.testing.assert_allclose(np.asarray(shifted), np.asarray(m.offsets) + 1.0, atol=ATOL)
    z = jax.vmap(lambda T: T.apply(jnp.zeros(3)))(m.T_start_camera)
    np.testing.assert_allclose(np.asarray(z), np.asarray(m.T_start_camera.translation), atol=ATOL)


@settings(max_examples=30, deadline=None)
@given(
    aperture=st.floats(0.0, 0.6),
    samples=st.integers(1, 40),
    angle=st.floats(-180, 180),
)
def test_shift_symmetric_about_centre(aperture, samples, angle):
    off = np.asarray(diagonal_shift(aperture, samples, angle_deg=angle).offsets, np.float64)
    np.testing.assert_allclose(off + off[::-1], 0.0, atol=1e-6)
    assert np.linalg.norm(off, axis=1).max() <= aperture / 2 + 1e-6
    assert np.linalg.norm(off[samples // 2]) <= aperture / (2 * max(samples - 1, 1)) + 1e-6


def test_motions_module_does_not_import_mujoco():
    code = "import sys, peeropt._geometry.motions; print(any(m.split('.')[0] == 'mujoco' for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr
