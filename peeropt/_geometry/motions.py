"""Peering motions: camera pose sequences relative to the camera's centre pose.

Convention: every pose is `T_start_camera`, mapping the camera frame of sample i to the camera frame of the
motion's centre sample (OpenCV axes: x right, y down, z forward; the rig's vertical is camera -y). `offsets`
are the camera centre in the motion plane, (camera x, camera y) in metres. The middle sample (index N // 2)
is at, or nearest to, the centre pose for the reference motions. Times run from 0 to `duration` seconds.

This module depends only on jax and numpy (no mujoco), so scene simulators can use it anywhere.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .cameras import Pose

__all__ = [
    "Motion",
    "horizontal_shift",
    "vertical_shift",
    "diagonal_shift",
    "axial_rotation",
    "polyline",
    "lissajous",
    "ordered_points",
    "motion_by_name",
    "MOTION_NAMES",
]

DEFAULT_FRAME_RATE = 30.0  # Hz, used when neither duration nor frame_rate is given.


class Motion(eqx.Module):
    """A camera motion of N samples.

    Attributes:
        name: what generated it ("horizontal", "rotation", "polyline", ...); static.
        times: (N,) sample times in seconds, starting at 0.
        T_start_camera: Pose batched (N,): camera i -> camera frame of the centre sample.
        offsets: (N, 2) camera centre in the motion plane (camera x, camera y), metres.
    """

    name: str = eqx.field(static=True)
    times: Float[ArrayLike, " n"]
    T_start_camera: Pose
    offsets: Float[ArrayLike, "n 2"]

    @property
    def samples(self) -> int:
        return int(self.times.shape[0])

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def in_world(self, T_world_start: Pose) -> Pose:
        """Camera poses `T_world_camera` (N,) for a centre pose `T_world_start` (unbatched)."""
        R = jnp.broadcast_to(T_world_start.rotation, (self.samples, 3, 3))
        t = jnp.broadcast_to(T_world_start.translation, (self.samples, 3))
        return Pose(R, t).compose(self.T_start_camera)

    def retimed(self, duration: float) -> Motion:
        """The same path with its samples spread uniformly over `duration` seconds."""
        return Motion(self.name, _times(self.samples, duration, None), self.T_start_camera, self.offsets)


def _times(samples: int, duration: float | None, frame_rate: float | None) -> jnp.ndarray:
    if duration is not None and frame_rate is not None:
        raise ValueError(f"give duration ({duration}) or frame_rate ({frame_rate}), not both")
    if frame_rate is None:
        frame_rate = DEFAULT_FRAME_RATE
    if not (math.isfinite(frame_rate) and frame_rate > 0):
        raise ValueError(f"frame_rate must be positive, got {frame_rate}")
    if duration is None:
        duration = (samples - 1) / frame_rate
    if not (math.isfinite(duration) and duration >= 0):
        raise ValueError(f"duration must be non-negative, got {duration}")
    if samples == 1:
        return jnp.zeros(1, jnp.float32)
    return jnp.asarray(np.linspace(0.0, duration, samples), jnp.float32)


def _check_samples(samples) -> int:
    if int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples}")
    return int(samples)


def _check_aperture(aperture) -> float:
    if not (math.isfinite(aperture) and aperture >= 0):
        raise ValueError(f"aperture must be a non-negative length in metres, got {aperture}")
    return float(aperture)


def _planar(name: str, xy: np.ndarray, times) -> Motion:
    """A motion in the camera's x-y plane with fixed orientation."""
    xy = np.asarray(xy, np.float64)
    n = xy.shape[0]
    translation = np.concatenate([xy, np.zeros((n, 1))], axis=1)
    rotation = np.broadcast_to(np.eye(3), (n, 3, 3))
    pose = Pose(jnp.asarray(rotation, jnp.float32), jnp.asarray(translation, jnp.float32))
    return Motion(name, times, pose, jnp.asarray(xy, jnp.float32))


def _symmetric(samples: int) -> np.ndarray:
    """Parameters in [-1/2, 1/2], symmetric about 0; the middle index N // 2 is at or nearest to 0."""
    if samples == 1:
        return np.zeros(1)
    return np.linspace(-0.5, 0.5, samples)


def diagonal_shift(
    aperture: float,
    samples: int,
    *,
    angle_deg: float = 45.0,
    duration: float | None = None,
    frame_rate: float | None = None,
) -> Motion:
    """A straight shift through the centre from -aperture/2 to +aperture/2, orientation fixed.

    The direction is (cos a, sin a) in (camera x, camera y): a = 0 is `horizontal_shift`, a = 90 deg is
    `vertical_shift` (towards camera +y, i.e. downwards); as seen in the image the angle turns clockwise.
    """
    samples, aperture = _check_samples(samples), _check_aperture(aperture)
    a = math.radians(angle_deg)
    s = aperture * _symmetric(samples)
    xy = np.stack([s * math.cos(a), s * math.sin(a)], axis=1)
    name = {0.0: "horizontal", 90.0: "vertical"}.get(float(angle_deg), "diagonal")
    return _planar(name, xy, _times(samples, duration, frame_rate))


def horizontal_shift(
    aperture: float, samples: int, *, duration: float | None = None, frame_rate: float | None = None
) -> Motion:
    """A shift along camera x from -aperture/2 to +aperture/2 through the centre, orientation fixed."""
    return diagonal_shift(aperture, samples, angle_deg=0.0, duration=duration, frame_rate=frame_rate)


def vertical_shift(
    aperture: float, samples: int, *, duration: float | None = None, frame_rate: float | None = None
) -> Motion:
    """A shift along camera y (from -aperture/2, up, to +aperture/2, down) through the centre."""
    return diagonal_shift(aperture, samples, angle_deg=90.0, duration=duration, frame_rate=frame_rate)


def _rotation_y(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def axial_rotation(
    aperture: float,
    samples: int,
    *,
    pivot_distance: float = 0.4,
    duration: float | None = None,
    frame_rate: float | None = None,
) -> Motion:
    """Yaw about a vertical axis (camera y) through a pivot `pivot_distance` m behind the camera.

    The camera centre moves on an arc of radius `pivot_distance` whose chord is `aperture` and the camera
    turns with it (it keeps looking radially outwards from the pivot): at yaw theta the centre is
    (d sin theta, 0, d cos theta - d) and the rotation is Ry(theta). Samples are uniform in theta, in
    [-asin(A / 2d), +asin(A / 2d)].
    """
    samples, aperture = _check_samples(samples), _check_aperture(aperture)
    d = float(pivot_distance)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"pivot_distance must be positive, got {pivot_distance}")
    if aperture > 2 * d:
        raise ValueError(f"aperture {aperture} m exceeds the longest chord 2 * pivot_distance = {2 * d} m")
    theta = 2.0 * math.asin(aperture / (2 * d)) * _symmetric(samples)
    centre = np.stack([d * np.sin(theta), np.zeros_like(theta), d * np.cos(theta) - d], axis=1)
    pose = Pose(jnp.asarray(_rotation_y(theta), jnp.float32), jnp.asarray(centre, jnp.float32))
    times = _times(samples, duration, frame_rate)
    return Motion("rotation", times, pose, jnp.asarray(centre[:, :2], jnp.float32))


def _check_points(points) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"points must have shape (K, 2) with K >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain non-finite values")
    return p


def polyline(
    points,
    samples: int,
    *,
    closed: bool = False,
    duration: float | None = None,
    frame_rate: float | None = None,
) -> Motion:
    """A path through `points` (K, 2) in (camera x, camera y) metres, resampled uniformly by arc length.

    The first and last samples are the first and last points (with `closed`, the path returns to the first
    point and the last sample stops one step before it, so a repeated loop has no duplicate frame).
    """
    samples = _check_samples(samples)
    p = _check_points(points)
    if closed:
        p = np.concatenate([p, p[:1]], axis=0)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    if total == 0.0:
        xy = np.broadcast_to(p[0], (samples, 2))
    else:
        s = np.arange(samples) * total / samples if closed else np.linspace(0.0, total, samples)
        xy = np.stack([np.interp(s, arc, p[:, 0]), np.interp(s, arc, p[:, 1])], axis=1)
    return _planar("polyline", xy, _times(samples, duration, frame_rate))


def lissajous(
    aperture_x: float,
    aperture_y: float,
    samples: int,
    *,
    freq_x: float = 1.0,
    freq_y: float = 2.0,
    phase: float = math.pi / 2,
    duration: float | None = None,
    frame_rate: float | None = None,
) -> Motion:
    """One period of x = (A_x / 2) sin(f_x t + phase), y = (A_y / 2) sin(f_y t), t over 2 pi.

    The defaults trace a figure eight. Samples are uniform in t (the end point, equal to the start, is left
    out) and the period is shifted so that the middle sample N // 2 is the point of the curve nearest the
    centre (the crossing of the figure eight).
    """
    samples = _check_samples(samples)
    ax, ay = _check_aperture(aperture_x), _check_aperture(aperture_y)
    if freq_x <= 0 or freq_y <= 0:
        raise ValueError(f"frequencies must be positive, got freq_x={freq_x}, freq_y={freq_y}")

    def curve(t):
        return np.stack([0.5 * ax * np.sin(freq_x * t + phase), 0.5 * ay * np.sin(freq_y * t)], axis=-1)

    period = 2 * math.pi
    fine = np.linspace(0.0, period, 4096, endpoint=False)
    t_mid = fine[np.argmin(np.linalg.norm(curve(fine), axis=-1))]
    t = t_mid + period * (np.arange(samples) - samples // 2) / samples
    return _planar("lissajous", curve(t), _times(samples, duration, frame_rate))


def ordered_points(
    points,
    order=None,
    *,
    duration: float | None = None,
    frame_rate: float | None = None,
) -> Motion:
    """One sample at each of `points` (K, 2) in (camera x, camera y) metres, visited in `order`.

    `order` is a sequence of indices into `points` (default: as given); an index may repeat.
    """
    p = _check_points(points)
    if order is None:
        order = np.arange(p.shape[0])
    order = np.asarray(order)
    if order.ndim != 1 or order.size < 1 or not np.issubdtype(order.dtype, np.integer):
        raise ValueError(f"order must be a non-empty 1-D integer sequence, got {order!r}")
    bad = np.flatnonzero((order < 0) | (order >= p.shape[0]))
    if bad.size:
        raise ValueError(f"order[{bad[0]}] = {order[bad[0]]} is outside [0, {p.shape[0]})")
    return _planar("points", p[order], _times(order.size, duration, frame_rate))


MOTION_NAMES = ("horizontal", "vertical", "diagonal", "rotation")


def motion_by_name(name: str, aperture: float, samples: int, **kw) -> Motion:
    """A reference motion by name: "horizontal", "vertical", "diagonal" or "rotation"."""
    makers = {
        "horizontal": horizontal_shift,
        "vertical": vertical_shift,
        "diagonal": diagonal_shift,
        "rotation": axial_rotation,
    }
    if name not in makers:
        raise ValueError(f"unknown motion {name!r}; expected one of {', '.join(MOTION_NAMES)}")
    return makers[name](aperture, samples, **kw)
