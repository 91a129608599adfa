"""Per-image pose corrections and their bounded reparameterisation.

A correction of image i is six numbers `(tx, ty, tz, rx, ry, rz)` in its camera frame: the camera centre moves
by `R_world_camera @ (tx, ty, tz)` (metres) and the rotation becomes `R_world_camera @ exp([r]_x)` (`r` an
axis-angle vector in radians). The solvers see unconstrained `z`: `correction = bound * tanh(z)` on the free
components (`RefinePosesOptions.dof`), 0 on the others, so a correction can never leave its bounds.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._geometry.cameras import matmul

__all__ = ["bounds", "to_corrections", "from_corrections", "rodrigues", "rodrigues_np", "apply_corrections"]


def bounds(max_translation: float, max_rotation: float, free: tuple[bool, ...]) -> np.ndarray:
    """(6,) bound of each component (0 for a fixed one): metres for the translation, radians for the rotation."""
    b = np.array([max_translation] * 3 + [max_rotation] * 3, np.float64)
    return np.where(np.asarray(free), b, 0.0)


def to_corrections(z, bound):
    """`bound * tanh(z)`: the corrections (..., 6) of unconstrained parameters z (..., 6)."""
    return jnp.asarray(bound, z.dtype) * jnp.tanh(z)


def from_corrections(corrections, bound, limit: float = 0.999) -> np.ndarray:
    """The parameters z whose corrections these are (numpy; clipped to `limit` of each bound)."""
    b = np.asarray(bound, np.float64)
    safe = np.where(b > 0, b, 1.0)
    ratio = np.clip(np.asarray(corrections, np.float64) / safe, -limit, limit)
    return np.where(b > 0, np.arctanh(ratio), 0.0)


def rodrigues(r):
    """The rotation matrix (3, 3) of an axis-angle vector r (3,) in radians; smooth (and its gradient finite)
    at r = 0."""
    theta2 = jnp.sum(r * r)
    small = theta2 < 1e-8
    t2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(t2)
    # sin(t)/t and (1 - cos(t))/t^2 with their Taylor series near 0.
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / t2)
    zero = jnp.zeros((), r.dtype)
    k = jnp.stack([jnp.stack([zero, -r[2], r[1]]), jnp.stack([r[2], zero, -r[0]]), jnp.stack([-r[1], r[0], zero])])
    return jnp.eye(3, dtype=r.dtype) + a * k + b * matmul(k, k)


def rodrigues_np(r) -> np.ndarray:
    """`rodrigues` in float64 numpy for a batch (..., 3)."""
    r = np.asarray(r, np.float64)
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    k = np.zeros(r.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(theta > 1e-8, np.sin(theta) / np.where(theta > 0, theta, 1.0), 1.0)
        b = np.where(theta > 1e-8, (1 - np.cos(theta)) / np.where(theta > 0, theta ** 2, 1.0), 0.5)
    return np.eye(3) + a * k + b * (k @ k)


def apply_corrections(rotation, translation, corrections) -> tuple[np.ndarray, np.ndarray]:
    """Corrected `T_world_camera` (float64): rotations (N, 3, 3) and translations (N, 3) from the originals and
    corrections (N, 6) as the module docstring defines them."""
    R = np.asarray(rotation, np.float64)
    c = np.asarray(corrections, np.float64)
    t = np.asarray(translation, np.float64) + np.einsum("nij,nj->ni", R, c[:, :3])
    R_new = R @ rodrigues_np(c[:, 3:])
    # Re-orthonormalise (the product of two rotations drifts by float64 rounding only).
    u, _, vt = np.linalg.svd(R_new)
    return u @ vt, t
