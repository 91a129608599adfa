"""View geometry of the autofocus: aperture and focal length of the sweep step, the ROI centre ray, and the
depth at which a view ray meets a fitted surface (docs/conventions.md for the frames)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .._geometry.cameras import Camera
from .._geometry.surfaces import Surface
from .._io.recordings import Recording

__all__ = ["sweep_geometry", "centre_ray", "surface_depth", "view_distance"]


def sweep_geometry(recording: Recording, view: Camera) -> tuple[float, float]:
    """(aperture A in metres, view focal length in pixels) for the one-pixel disparity step `1 / (f A)`.

    A is the largest distance between two camera centres projected on the view's image plane (x-y of the view
    frame); f is the mean of the view's fx and fy.
    """
    R = np.asarray(view.T_world_camera.rotation, np.float64)
    c = np.asarray(view.T_world_camera.translation, np.float64)
    xy = ((recording.translation - c) @ R)[:, :2]
    hull = _hull_points(xy)
    diff = hull[:, None, :] - hull[None, :, :]
    aperture = float(np.sqrt(np.max(np.sum(diff**2, -1))))
    f = 0.5 * (float(view.intrinsics.fx) + float(view.intrinsics.fy))
    return aperture, f


def _hull_points(xy: np.ndarray) -> np.ndarray:
    """The extreme points of a 2-D point set (a superset of its convex hull's vertices), to keep the pairwise
    search small for long recordings."""
    if len(xy) <= 256:
        return xy
    angles = np.linspace(0.0, np.pi, 90, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles)], -1)
    proj = xy @ dirs.T
    idx = np.unique(np.concatenate([proj.argmin(0), proj.argmax(0)]))
    return xy[idx]


def centre_ray(view: Camera, roi) -> np.ndarray:
    """View-frame direction (z = 1) of the ray through the ROI centre (the image centre without an ROI)."""
    intr = view.intrinsics
    if roi is None:
        u, v = (intr.width - 1) / 2.0, (intr.height - 1) / 2.0
    else:
        x, y, w, h = roi
        u, v = x + (w - 1) / 2.0, y + (h - 1) / 2.0
    return np.array([(u - float(intr.cx)) / float(intr.fx), (v - float(intr.cy)) / float(intr.fy), 1.0])


def surface_depth(surface: Surface, view: Camera, direction_view: Float[ArrayLike, " 3"]) -> float:
    """View-frame depth where the view ray along `direction_view` (z = 1) meets `surface`; NaN on a miss."""
    d = np.asarray(direction_view, np.float32)
    t, hit = _ray_depth(surface, view.T_world_camera.rotation, view.T_world_camera.translation, d)
    return float(t) if bool(hit) else float("nan")


@jax.jit
def _ray_depth(surface: Surface, R, c, d):
    """(t, hit) of the view ray along d (view frame) on `surface`; one compiled program for the handful of
    operations (a first call compiled each of them alone: 80-90 ms apiece on a GPU)."""
    if surface.frame == "view":
        return surface.intersect(jnp.zeros(3, jnp.float32), d)
    return surface.intersect(c, R @ d)


def view_distance(surface: Surface, view: Camera, roi_ray: Float[ArrayLike, " 3"]) -> float:
    """`AutofocusResult.distance` of a surface: the depth at the image centre, or along `roi_ray` (the ROI
    centre ray) when the centre ray misses it; NaN when both miss."""
    depth = surface_depth(surface, view, centre_ray(view, None))
    if not math.isfinite(depth):
        depth = surface_depth(surface, view, roi_ray)
    return depth
