"""Rigid poses, pinhole intrinsics and cameras.

Convention (docs/conventions.md): OpenCV camera axes (x right, y down, z forward); `T_world_camera` maps camera
coordinates to world coordinates; pixel (row 0, column 0) is centred at (u, v) = (0, 0).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

# Geometry runs at full float32 precision on every backend: accelerators default to reduced-precision (TF32)
# float32 products, which moves a projection 1000 pixels out by about a pixel.
HIGHEST = jax.lax.Precision.HIGHEST


def matmul(a, b):
    """`a @ b` at full float32 precision (see HIGHEST)."""
    return jnp.matmul(a, b, precision=HIGHEST)

__all__ = [
    "Pose",
    "Intrinsics",
    "Camera",
    "rotation_xyz",
    "look_at",
    "pinhole_from_fov",
]

# Minimum camera-frame depth (metres) for a point to count as in front of a camera.
MIN_DEPTH = 1e-6


class Pose(eqx.Module):
    """A rigid transform `X_dst = rotation @ X_src + translation`, possibly batched.

    Name variables after the frames: `T_world_camera = Pose(R, t)` maps camera to world coordinates.

    Attributes:
        rotation: (..., 3, 3) rotation matrix.
        translation: (..., 3) translation.
    """

    rotation: Float[ArrayLike, "*batch 3 3"]
    translation: Float[ArrayLike, "*batch 3"]

    @staticmethod
    def identity(dtype=jnp.float32) -> Pose:
        return Pose(jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype=dtype))

    @staticmethod
    def from_matrix(matrix) -> Pose:
        """From a (..., 3, 4) or (..., 4, 4) matrix [R | t]."""
        m = jnp.asarray(matrix)
        return Pose(m[..., :3, :3], m[..., :3, 3])

    def as_matrix(self) -> Float[Array, "*batch 4 4"]:
        """The (..., 4, 4) homogeneous matrix."""
        batch = self.translation.shape[:-1]
        top = jnp.concatenate([self.rotation, self.translation[..., None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), batch + (1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    def inverse(self) -> Pose:
        """The inverse transform: `T_camera_world = T_world_camera.inverse()`."""
        rt = jnp.swapaxes(self.rotation, -1, -2)
        return Pose(rt, -jnp.einsum("...ij,...j->...i", rt, self.translation, precision=HIGHEST))

    def compose(self, other: Pose) -> Pose:
        """`T_a_c = T_a_b.compose(T_b_c)`."""
        r = jnp.einsum("...ij,...jk->...ik", self.rotation, other.rotation, precision=HIGHEST)
        t = jnp.einsum("...ij,...j->...i", self.rotation, other.translation, precision=HIGHEST) + self.translation
        return Pose(r, t)

    def apply(self, points: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3"]:
        """Transform points (..., 3) from the source to the destination frame (pose unbatched)."""
        rotated = matmul(points, self.rotation.T)
        return rotated + jnp.broadcast_to(self.translation, rotated.shape)

    def __getitem__(self, index) -> Pose:
        return Pose(self.rotation[index], self.translation[index])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.translation.shape[:-1])


class Intrinsics(eqx.Module):
    """Pinhole intrinsics `u = fx x / z + cx`, `v = fy y / z + cy` for images of `height` x `width` pixels.

    fx, fy, cx, cy are arrays of shape () or (N,) (one camera per image). width and height are static.
    """

    fx: Float[ArrayLike, "*batch"]
    fy: Float[ArrayLike, "*batch"]
    cx: Float[ArrayLike, "*batch"]
    cy: Float[ArrayLike, "*batch"]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __check_init__(self):
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got width={self.width}, height={self.height}")

    def matrix(self) -> Float[Array, "*batch 3 3"]:
        """The (..., 3, 3) calibration matrix K."""
        fx, fy, cx, cy = jnp.broadcast_arrays(self.fx, self.fy, self.cx, self.cy)
        z, o = jnp.zeros_like(fx), jnp.ones_like(fx)
        return jnp.stack(
            [jnp.stack([fx, z, cx], -1), jnp.stack([z, fy, cy], -1), jnp.stack([z, z, o], -1)], -2
        )

    def project(self, points_camera: Float[ArrayLike, "... 3"]):
        """Project camera-frame points (..., 3) to pixels; returns (uv (..., 2), in_front (...))."""
        z = points_camera[..., 2]
        in_front = z > MIN_DEPTH
        # Double where: keep the division finite (and its gradient) for points behind the camera.
        zs = jnp.where(in_front, z, 1.0)
        u = self.fx * points_camera[..., 0] / zs + self.cx
        v = self.fy * points_camera[..., 1] / zs + self.cy
        return jnp.stack([u, v], -1), in_front

    def rays(self, dtype=jnp.float32) -> Float[Array, "h w 3"]:
        """Camera-frame ray directions (H, W, 3) through every pixel centre, with z = 1 (unbatched)."""
        u = jnp.arange(self.width, dtype=dtype)
        v = jnp.arange(self.height, dtype=dtype)
        uu, vv = jnp.meshgrid(u, v)  # (H, W) each: uu varies along columns.
        x = (uu - self.cx) / self.fx
        y = (vv - self.cy) / self.fy
        return jnp.stack([x, y, jnp.ones_like(x)], -1)

    def __getitem__(self, index) -> Intrinsics:
        pick = lambda a: a if jnp.ndim(a) == 0 else a[index]
        return Intrinsics(pick(self.fx), pick(self.fy), pick(self.cx), pick(self.cy), self.width, self.height)

    def resized(self, width: int, height: int) -> Intrinsics:
        """The same field of view at another resolution (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        values = (self.fx, self.fy, self.cx, self.cy)
        resize = _resized if all(isinstance(a, jax.Array) for a in values) else _resized.__wrapped__
        return Intrinsics(*resize(*values, sx, sy), int(width), int(height))


@jax.jit
def _resized(fx, fy, cx, cy, sx, sy):
    """`Intrinsics.resized`'s arithmetic as one program for JAX arrays (eagerly, each operation compiled alone
    on its first call: 80-90 ms apiece on a GPU); `__wrapped__` keeps numpy values in numpy."""
    return fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5


def pinhole_from_fov(fov_deg: float, width: int, height: int) -> Intrinsics:
    """Square-pixel pinhole camera centred on the image with horizontal field of view `fov_deg` (degrees)."""
    if not (0.0 < float(fov_deg) < 180.0) or not math.isfinite(float(fov_deg)):
        raise ValueError(f"field of view must be in (0, 180) degrees, got {fov_deg}")
    f = (width / 2.0) / math.tan(math.radians(float(fov_deg)) / 2.0)
    return Intrinsics(
        jnp.asarray(f, jnp.float32),
        jnp.asarray(f, jnp.float32),
        jnp.asarray((width - 1) / 2.0, jnp.float32),
        jnp.asarray((height - 1) / 2.0, jnp.float32),
        int(width),
        int(height),
    )


class Camera(eqx.Module):
    """A camera: intrinsics (with output size) and its pose `T_world_camera`."""

    intrinsics: Intrinsics
    T_world_camera: Pose

    def project_world(self, points_world: Float[ArrayLike, "... 3"]):
        """World points (..., 3) -> (uv (..., 2), in_front (...)) for an unbatched camera."""
        T_camera_world = self.T_world_camera.inverse()
        return self.intrinsics.project(T_camera_world.apply(points_world))

    @property
    def center(self) -> Float[Array, "*batch 3"]:
        return self.T_world_camera.translation


def rotation_xyz(rx, ry, rz) -> Float[Array, "3 3"]:
    """Rotation `Rz(rz) @ Ry(ry) @ Rx(rx)` (radians): first about x, then y, then z (fixed axes)."""
    rx, ry, rz = (jnp.asarray(a) for a in (rx, ry, rz))
    cx, sx, cy, sy, cz, sz = jnp.cos(rx), jnp.sin(rx), jnp.cos(ry), jnp.sin(ry), jnp.cos(rz), jnp.sin(rz)
    o, z = jnp.ones_like(cx), jnp.zeros_like(cx)
    Rx = jnp.stack([jnp.stack([o, z, z]), jnp.stack([z, cx, -sx]), jnp.stack([z, sx, cx])])
    Ry = jnp.stack([jnp.stack([cy, z, sy]), jnp.stack([z, o, z]), jnp.stack([-sy, z, cy])])
    Rz = jnp.stack([jnp.stack([cz, -sz, z]), jnp.stack([sz, cz, z]), jnp.stack([z, z, o])])
    return matmul(matmul(Rz, Ry), Rx)


def look_at(eye, target, up=(0.0, -1.0, 0.0)) -> Pose:
    """`T_world_camera` of a camera at `eye` looking at `target`; camera y points away from `up`.

    With the default up = -y (world y down, like the camera), a camera at the origin looking at +z has the
    identity rotation.
    """
    eye, target, up = (jnp.asarray(a, jnp.float32) for a in (eye, target, up))
    z = target - eye
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(-up, z)
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)
    return Pose(jnp.stack([x, y, z], axis=1), eye)


def check_rotation(rotation: np.ndarray, tol: float = 1e-4) -> str | None:
    """Return why a (3, 3) matrix is not a rotation (None when it is one). Host-side validation."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        return f"rotation has shape {r.shape}, expected (3, 3)"
    if not np.all(np.isfinite(r)):
        return "rotation has non-finite entries"
    ortho = np.abs(r @ r.T - np.eye(3)).max()
    if ortho > tol:
        return f"rotation is not orthonormal (max |R R^T - I| = {ortho:.3g} > {tol:g})"
    det = np.linalg.det(r)
    if abs(det - 1.0) > tol:
        return f"rotation has determinant {det:.6g}, expected +1 (a reflection or a scaled matrix)"
    return None

