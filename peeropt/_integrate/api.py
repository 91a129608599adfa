"""The synthetic-aperture integrator: average posed images where a virtual camera's rays meet a focal surface.

Convention (docs/conventions.md): for each output pixel of the view, cast its ray, intersect the surface,
project the point into every recorded image, sample bilinearly between pixel centres (pixel (0, 0) centred at
(0, 0)), and average with the per-pixel alpha of each image as weight. Points behind a camera or outside the
hull of its pixel centres contribute nothing. Uncovered output pixels have weight 0 and value 0, never NaN.

Memory grows with the output size, not with the number of images: a `lax.scan` over the images carries only
the (H, W, C) accumulator.
"""

from __future__ import annotations

import functools
import importlib.util
import weakref
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Real

from .._errors import MaskError, OptionError, SurfaceError
from .._geometry.cameras import MIN_DEPTH, Camera, Intrinsics, Pose
from .._geometry.surfaces import Plane, Surface, is_concrete
from .._io.masks import check_masks
from .._io.recordings import Recording
from . import pallas as _pallas
from . import triton_kernel as _triton
from . import xla as _kernels
from .dispatch import METHODS, Backend, Facts, Method, needs_plane, parse_method, pick
from .robust import REDUCTIONS, robust_sums

ROBUST_TILE_ROWS = 16  # view rows per step of a median / trimmed-mean integral

__all__ = [
    "Integral",
    "integrate",
    "integrate_arrays",
    "focal_stack",
    "surface_points",
    "default_view",
    "resolve_view",
    "pinhole_view",
    "view_camera",
    "stack_surfaces",
    "choose_method",
    "Method",
    "METHODS",
]


class Integral(NamedTuple):
    """An integral image and its coverage.

    Attributes:
        image: (..., H, W, C) float alpha-weighted mean of the views, 0 where uncovered.
        weight: (..., H, W) sum of the alphas that contributed (the number of views without masks).
    """

    image: Float[Array, "... h w c"]
    weight: Float[Array, "... h w"]


def surface_points(surface: Surface, view: Camera) -> tuple[Float[Array, "h w 3"], Bool[Array, "h w"]]:
    """World points (H, W, 3) where the view's pixel rays meet `surface`, and which rays hit it in front."""
    dirs_view = view.intrinsics.rays(dtype=view.T_world_camera.rotation.dtype)
    R, c = view.T_world_camera.rotation, view.T_world_camera.translation
    if surface.frame == "view":
        t, hit = surface.intersect(jnp.zeros(3, dirs_view.dtype), dirs_view)
        points_view = dirs_view * t[..., None]
        points_world = _kernels._mm(points_view, R.T) + c[None, None, :]
    else:
        dirs_world = _kernels._mm(dirs_view, R.T)
        t, hit = surface.intersect(c, dirs_world)
        points_world = c[None, None, :] + dirs_world * t[..., None]
    return points_world, hit


def _sample_one(image_flat, width, height, fx, fy, cx, cy, R, t, alpha_flat, points, valid):
    """Bilinear samples of one image at the projections of `points` (P, 3): (value (P, C), weight (P,))."""
    p_cam = _kernels._mm(points - t[None, :], R)  # X_camera = R_world_camera^T (X_world - t_world_camera)
    z = p_cam[:, 2]
    front = z > MIN_DEPTH
    # Double where: keep u, v (and their gradients) finite for points behind the camera.
    zs = jnp.where(front, z, 1.0)
    u = fx * p_cam[:, 0] / zs + cx
    v = fy * p_cam[:, 1] / zs + cy
    inside = valid & front & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    u = jnp.where(inside, u, 0.0)
    v = jnp.where(inside, v, 0.0)
    u0 = jnp.clip(jnp.floor(u), 0, width - 2)
    v0 = jnp.clip(jnp.floor(v), 0, height - 2)
    fu = u - u0
    fv = v - v0
    i00 = (v0.astype(jnp.int32) * width + u0.astype(jnp.int32))
    idx = jnp.stack([i00, i00 + 1, i00 + width, i00 + width + 1], axis=0)  # (4, P)
    w = jnp.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=0)  # (4, P)
    m = inside.astype(w.dtype)
    if alpha_flat is not None:
        w = w * jnp.take(alpha_flat, idx, axis=0)
    w = w * m[None, :]
    g = jnp.take(image_flat, idx, axis=0).astype(w.dtype)  # (4, P, C)
    value = jnp.einsum("kp,kpc->pc", w, g, precision=jax.lax.Precision.HIGHEST)
    # Without masks a view's weight is exactly 1 (the bilinear weights sum to 1 only up to rounding).
    return value, (m if alpha_flat is None else jnp.sum(w, axis=0))


def _accumulate(images, cameras: Camera, alpha, points, valid, chunk: int):
    """Sum over images of alpha-weighted bilinear samples at `points` (P, 3): (sum (P, C), weight (P,))."""
    n, h, w, c = images.shape
    intr = cameras.intrinsics
    fx, fy, cx, cy = (jnp.broadcast_to(jnp.asarray(a, points.dtype), (n,)) for a in (intr.fx, intr.fy, intr.cx,
                                                                                      intr.cy))
    R = cameras.T_world_camera.rotation.astype(points.dtype)
    t = cameras.T_world_camera.translation.astype(points.dtype)
    images_flat = images.reshape(n, h * w, c)
    alpha_flat = None if alpha is None else alpha.reshape(n, h * w).astype(points.dtype)
    active = jnp.ones((n,), bool)
    pad = (-n) % chunk
    if pad:
        padn = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)
        images_flat, fx, fy, cx, cy, R, t = (padn(a) for a in (images_flat, fx, fy, cx, cy, R, t))
        alpha_flat = None if alpha_flat is None else padn(alpha_flat)
        active = jnp.concatenate([active, jnp.zeros((pad,), bool)])
    groups = (n + pad) // chunk
    split = lambda a: a.reshape((groups, chunk) + a.shape[1:])
    xs = tuple(split(a) for a in (images_flat, fx, fy, cx, cy, R, t, active))
    xs = xs + ((split(alpha_flat),) if alpha_flat is not None else ())

    def one(img, fx_, fy_, cx_, cy_, R_, t_, act, a_=None):
        val, wt = _sample_one(img, w, h, fx_, fy_, cx_, cy_, R_, t_, a_, points, valid & act)
        return val, wt

    def step(carry, x):
        acc, wsum = carry
        val, wt = jax.vmap(one)(*x)
        return (acc + jnp.sum(val, 0), wsum + jnp.sum(wt, 0)), None

    p = points.shape[0]
    init = (jnp.zeros((p, c), points.dtype), jnp.zeros((p,), points.dtype))
    (acc, wsum), _ = jax.lax.scan(step, init, xs)
    return acc, wsum


def _normalise(acc, wsum):
    covered = wsum > 1e-6
    # Double where: no 0/0 (value or gradient) on uncovered pixels.
    image = acc / jnp.where(covered, wsum, 1.0)[..., None]
    return jnp.where(covered[..., None], image, 0.0), jnp.where(covered, wsum, 0.0)


def _view_points(surface: Surface, view: Camera, dtype):
    """View-frame points (H, W, 3) where the view's rays meet `surface`, and which rays hit it in front."""
    dirs_view = view.intrinsics.rays(dtype=dtype)
    if surface.frame == "view":
        t, hit = surface.intersect(jnp.zeros(3, dtype), dirs_view)
    else:
        R, c = view.T_world_camera.rotation.astype(dtype), view.T_world_camera.translation.astype(dtype)
        t, hit = surface.intersect(c, _kernels._mm(dirs_view, R.T))
    return dirs_view * t[..., None], hit


def _view_plane(plane: Plane, view: Camera, dtype):
    """(normal, offset) of `plane` in the view frame."""
    n, d = plane.normal.astype(dtype), jnp.asarray(plane.offset, dtype)
    if plane.frame == "view":
        return n, d
    # n . X_world = d with X_world = R_v X_view + c_v.
    R, c = view.T_world_camera.rotation.astype(dtype), view.T_world_camera.translation.astype(dtype)
    return _kernels._mm(n[None, :], R)[0], d - jnp.sum(n * c)


def _gpu_plane_sums(src, maps, hit, **kw):
    """The GPU kernel's plane sums (`pallas.plane_sums`' arguments and result): the Triton kernel called through
    jax-triton (`triton_kernel`) where `triton_kernel.available()` says so, else the Pallas one (JAX's Pallas
    Triton backend, deprecated)."""
    if _triton.available():
        return _triton.plane_sums(src, maps, hit, **kw)
    return _pallas.plane_sums(src, maps, hit, **kw)


def _integrate_one(src, packed_channels, width, height, cameras, view, surface, alpha, chunk, method, dtype):
    """Sums (C of (Hv, Wv)) and weight (Hv, Wv) for one surface, by the plane or the points path."""
    if method == "shift":
        _, hit = _view_points(surface, view, dtype)
        n, d = _view_plane(surface, view, dtype)
        maps = _kernels.plane_maps(cameras, view, n, d, dtype)
        return _kernels.accumulate_shift(src, packed_channels, maps, hit, width, height, alpha, dtype)
    if method in ("pallas", "pallas-shift"):
        _, hit = _view_points(surface, view, dtype)
        n, d = _view_plane(surface, view, dtype)
        maps = _kernels.plane_maps(cameras, view, n, d, dtype)
        return _gpu_plane_sums(src, maps, hit, channels=packed_channels, width=width, height=height,
                               view_width=hit.shape[1], view_height=hit.shape[0], shift=method == "pallas-shift")
    if method == "plane":
        _, hit = _view_points(surface, view, dtype)
        n, d = _view_plane(surface, view, dtype)
        maps = _kernels.plane_maps(cameras, view, n, d, dtype)
        vv, uu = jnp.meshgrid(jnp.arange(hit.shape[0], dtype=dtype), jnp.arange(hit.shape[1], dtype=dtype),
                              indexing="ij")
        coords = (uu, vv)
    else:
        pts, hit = _view_points(surface, view, dtype)
        maps = _kernels.point_maps(cameras, view, dtype)
        coords = (pts[..., 0], pts[..., 1], pts[..., 2])
    return _kernels.accumulate(src, packed_channels, maps, coords, hit, width, height, alpha, chunk, dtype,
                               method == "plane")


def choose_method(recording_or_cameras, surface: Surface, view: Camera, method: str = "auto") -> str:
    """The XLA sampler that `method` runs for this call ("shift", "plane" or "points"; rules 4 and 5 of
    `dispatch.pick`): for "auto" and "plane" on a Plane, "shift" when every image is a pure sub-pixel translation
    of the view on it (checked on the host in float64 to 1e-4 pixels, concrete inputs only), else "plane";
    "points" for curved surfaces; any other method is returned as is. `integrate`'s "auto" may run "pallas" or
    "cpu" instead where they apply. All three are differentiable."""
    m = parse_method(method)
    plane = isinstance(surface, Plane)
    needs_plane(m, type(surface).__name__, plane)
    if m in (Method.AUTO, Method.XLA) and not plane:
        return Method.POINTS.value
    if m is Method.XLA:
        return Method.PLANE.value
    if m not in (Method.AUTO, Method.PLANE):
        return m.value
    return "shift" if _is_shift(recording_or_cameras, surface, view) else "plane"


def _is_shift(recording_or_cameras, surface: Plane, view: Camera) -> bool:
    """Every image is a pure sub-pixel translation of the view on this plane (each layer of a stack), checked on
    the host in float64 to 1e-4 pixels; False for traced inputs."""
    if not isinstance(recording_or_cameras, (Recording, Camera)):
        return False
    if not is_concrete((recording_or_cameras, surface, view)):
        return False
    Kv, Rv, cv = _host_camera(view)
    normals, offsets = [], []
    for layer in _host_layers(surface):
        n = np.asarray(layer.normal, np.float64)
        d = float(np.asarray(layer.offset, np.float64))
        if layer.frame == "world":
            n, d = n @ Rv, d - float(n @ cv)
        normals.append(n)
        offsets.append(d)
    return _kernels.is_shift(_shift_setup(recording_or_cameras, view), np.stack(normals), np.array(offsets),
                             view.intrinsics.width, view.intrinsics.height)


def _shift_setup(source, view: Camera):
    """`xla.plane_map_parts` of the images of `source` (a Recording or batched cameras) and the view, in float64
    numpy on the host (no device round trips), remembered for the last source of each view while both live:
    integrals of one recording and view on new planes then pay only the planes' part of the test."""
    got = _SHIFT_SETUPS.get(view)
    if got is not None and got[0]() is source:
        return got[1]
    if isinstance(source, Recording):
        K = _kernels.pinhole_np(source.fx, source.fy, source.cx, source.cy)
        R, t = np.asarray(source.rotation, np.float64), np.asarray(source.translation, np.float64)
    else:
        K, R, t = _host_cameras(source)
    setup = _kernels.plane_map_parts(K, R, t, *_host_camera(view))
    _SHIFT_SETUPS.put(view, (weakref.ref(source), setup))
    return setup


PARALLEL_TOL = 1e-6  # rotation entries and relative intrinsics that count as equal in `_parallel_cameras`


def _parallel_cameras(recording: Recording, view: Camera) -> bool:
    """Whether every image and the view share one rotation and one set of intrinsics (to 1e-6, a little looser
    than a translation needs): what the usual pure translations have, tested in microseconds (the recording's
    part once per recording) before `_is_shift`'s full test on the plane."""
    same = _PARALLEL.get(recording)
    if same is None:
        R = np.asarray(recording.rotation, np.float64)
        k = np.stack([np.asarray(x, np.float64) for x in (recording.fx, recording.fy, recording.cx, recording.cy)])
        same = bool(np.ptp(R, axis=0).max() <= PARALLEL_TOL and np.all(np.ptp(k, axis=1) <= PARALLEL_TOL * np.abs(
            k[:, 0]).clip(1.0)))
        _PARALLEL.put(recording, same)
    if not same or not is_concrete(view):
        return False
    K, R, _ = _host_camera(view)
    k0 = np.array([float(np.ravel(x)[0]) for x in (recording.fx, recording.fy, recording.cx, recording.cy)])
    kv = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    return bool(np.abs(R - np.asarray(recording.rotation[0], np.float64)).max() <= PARALLEL_TOL
                and np.all(np.abs(kv - k0) <= PARALLEL_TOL * np.abs(k0).clip(1.0)))


class _ByIdentity:
    """Values kept per live object, keyed by its identity (cameras and surfaces are immutable but not
    hashable); an entry goes when its object is collected."""

    def __init__(self):
        self._items: dict[int, tuple[weakref.ref, object]] = {}

    def get(self, obj):
        got = self._items.get(id(obj))
        return got[1] if got is not None and got[0]() is obj else None

    def put(self, obj, value) -> None:
        key = id(obj)
        self._items[key] = (weakref.ref(obj, lambda _, key=key: self._items.pop(key, None)), value)


_HOST_CAMERAS = _ByIdentity()
_HOST_SURFACES = _ByIdentity()
_PARALLEL = _ByIdentity()
_SHIFT_SETUPS = _ByIdentity()


def _host_cameras(cams: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K (N, 3, 3), R (N, 3, 3), t (N, 3)) of batched cameras in float64 numpy, from the leaves in numpy (jnp
    operations would be traced under an enclosing jit)."""
    R = np.asarray(cams.T_world_camera.rotation, np.float64)
    t = np.asarray(cams.T_world_camera.translation, np.float64)
    intr = cams.intrinsics
    fx, fy, cx, cy = (np.broadcast_to(np.asarray(x, np.float64), R.shape[:-2]) for x in (intr.fx, intr.fy,
                                                                                       intr.cx, intr.cy))
    K = np.zeros(R.shape)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, cx, cy, 1.0
    return K, R, t


def _host_camera(view: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, R, c) of an unbatched camera in float64 numpy, fetched in one transfer (and remembered for the
    cameras `resolve_view` makes from a recording, which are reused call after call)."""
    got = _HOST_CAMERAS.get(view)
    if got is not None:
        return got
    vi = view.intrinsics
    fx, fy, cx, cy, R, c = jax.device_get((vi.fx, vi.fy, vi.cx, vi.cy, view.T_world_camera.rotation,
                                           view.T_world_camera.translation))
    K = np.array([[float(fx), 0.0, float(cx)], [0.0, float(fy), float(cy)], [0.0, 0.0, 1.0]])
    return K, np.asarray(R, np.float64), np.asarray(c, np.float64)


def _host_layers(surface: Surface) -> list[Surface]:
    """The surface (or each layer of a stacked one) with numpy leaves, fetched in one transfer and remembered
    while the (immutable) surface lives, so that integrating one surface again reads nothing back."""
    layers = _HOST_SURFACES.get(surface)
    if layers is None:
        host = jax.device_get(surface)
        batch = _surface_batch(host)
        layers = [host] if batch is None else [jax.tree.map(lambda x, k=k: x[k], host) for k in range(batch)]
        _HOST_SURFACES.put(surface, layers)
    return layers


def _corner_rays(planes: Sequence[Plane], view: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each plane (numpy leaves) and each corner pixel of the view, in float64 and the view frame:
    (n . r (K, 4), offsets d (K,), |n| |r| (K, 4)), r the corner's ray K_v^-1 (u, v, 1) and n . X = d the plane.
    The ray meets the plane at t = d / (n . r), whose denominator is linear in the pixel."""
    K, R, c = _host_camera(view)
    n = np.stack([np.asarray(p.normal, np.float64) for p in planes])
    d = np.array([float(np.asarray(p.offset, np.float64)) for p in planes])
    world = np.array([p.frame == "world" for p in planes])
    n_view = np.where(world[:, None], n @ R, n)
    d_view = np.where(world, d - n @ c, d)
    w, h = view.intrinsics.width, view.intrinsics.height
    corners = np.array([[0.0, 0.0, 1.0], [w - 1.0, 0.0, 1.0], [0.0, h - 1.0, 1.0], [w - 1.0, h - 1.0, 1.0]])
    rays = corners @ np.linalg.inv(K).T  # (4, 3)
    scale = np.linalg.norm(n_view, axis=1)[:, None] * np.linalg.norm(rays, axis=1)[None, :]
    return n_view @ rays.T, d_view, scale


def _planes_seen_on_host(planes: Sequence[Plane], view: Camera) -> np.ndarray:
    """(K,) bools: a corner pixel's ray meets the plane (numpy leaves) in front of the view, by the same test as
    `Plane.intersect` in float64 (a linear function of the pixel has its largest value at a corner)."""
    nd, d, _ = _corner_rays(planes, view)
    ok = np.abs(nd) > 1e-6
    return np.any(ok & (d[:, None] / np.where(ok, nd, 1.0) > 1e-6), axis=1)


@jax.default_matmul_precision("highest")
@eqx.filter_jit
def _integrate_core(src, packed_channels: int, width: int, height: int, cameras: Camera, view: Camera,
                    surface: Surface, alpha, chunk: int, method: str) -> Integral:
    dtype = view.T_world_camera.rotation.dtype
    batch = _surface_batch(surface)
    a = None if alpha is None else alpha.reshape(alpha.shape[0], -1)
    run = lambda s: _integrate_one(src, packed_channels, width, height, cameras, view, s, a, chunk, method, dtype)
    if batch is None:
        sums, wsum = run(surface)
    elif method in ("pallas", "pallas-shift"):
        # Every layer in one kernel launch (the layers are an axis of its grid).
        def layer_maps(s):
            _, hit = _view_points(s, view, dtype)
            n, d = _view_plane(s, view, dtype)
            return _kernels.plane_maps(cameras, view, n, d, dtype), hit

        maps, hit = jax.vmap(layer_maps)(surface)
        sums, wsum = _gpu_plane_sums(src, maps, hit, channels=packed_channels, width=width, height=height,
                                     view_width=hit.shape[2], view_height=hit.shape[1], shift=method == "pallas-shift")
    elif method == "shift":
        # One pass per layer: a vmap would turn the shift path's per-image offsets into scatters.
        outs = [run(jax.tree.map(lambda x, k=k: x[k], surface)) for k in range(batch)]
        sums = tuple(jnp.stack([o[0][c] for o in outs]) for c in range(len(outs[0][0])))
        wsum = jnp.stack([o[1] for o in outs])
    else:
        sums, wsum = jax.vmap(run)(surface)
    acc = jnp.stack(sums, axis=-1)
    image, weight = _normalise(acc, wsum)
    return Integral(image, weight)


@jax.default_matmul_precision("highest")
@eqx.filter_jit
def _integrate_robust(src, packed_channels: int, width: int, height: int, cameras: Camera, view: Camera,
                      surface: Surface, alpha, trim, *, reduce: str, tile_rows: int) -> Integral:
    """The median / trimmed-mean integral (`robust.robust_sums`) on the points path's geometry."""
    dtype = view.T_world_camera.rotation.dtype
    pts, hit = _view_points(surface, view, dtype)
    maps = _kernels.point_maps(cameras, view, dtype)
    a = None if alpha is None else alpha.reshape(alpha.shape[0], -1)
    image, weight = robust_sums(src, packed_channels, width, height, maps, pts, hit, a, reduce=reduce, trim=trim,
                                tile_rows=tile_rows, dtype=dtype)
    return Integral(image, weight)


def _check_reduce(reduce: str, trim: float, method, surface) -> None:
    if reduce not in REDUCTIONS:
        raise OptionError(f"reduce must be one of {', '.join(REDUCTIONS)}, got {reduce!r}")
    if reduce == "trimmed" and not 0.0 <= float(trim) < 0.5:
        raise OptionError(f"trim must be in [0, 0.5) (the fraction dropped at each end), got {trim!r}")
    if reduce != "mean" and str(method) not in ("auto", "xla", "points"):
        raise OptionError(f"reduce={reduce!r} runs on the points path; method {str(method)!r} does not apply")
    if reduce != "mean" and _surface_batch(surface) is not None:
        raise OptionError(f"reduce={reduce!r} takes one surface, not a batch (integrate each layer)")


def _pallas_available(pixels, alpha) -> bool:
    """`pallas.available` for the sampler's source that `pixels()` makes (packed on first use): asked for only on
    a GPU, so that the CPU backend never packs the images to find out."""
    return jax.default_backend() == "gpu" and _pallas.available(*pixels(), alpha)


def _source(images):
    """The images as the sampler reads them: packed int32 pixels (uint8, C <= 4) or (N, H * W, C) values."""
    n, h, w, c = images.shape
    if _kernels.packable(images):
        return _kernels.pack_pixels(images), c
    return images.reshape(n, h * w, c), 0


@jax.default_matmul_precision("highest")
@eqx.filter_jit
def _integrate_reference(images, cameras, view, surface, alpha, chunk: int) -> Integral:
    batch = _surface_batch(surface)
    if batch is None:
        pts, hit = surface_points(surface, view)
    else:
        pts, hit = jax.vmap(surface_points, in_axes=(0, None))(surface, view)
    shape = hit.shape
    acc, wsum = _accumulate(images, cameras, alpha, pts.reshape(-1, 3), hit.reshape(-1), chunk)
    image, weight = _normalise(acc, wsum)
    return Integral(image.reshape(shape + (images.shape[-1],)), weight.reshape(shape))


def integrate_arrays(
    images: Real[ArrayLike, "n h w c"],
    cameras: Camera,
    view: Camera,
    surface: Surface,
    alpha: Float[ArrayLike, "n h w"] | None = None,
    *,
    chunk: int = 1,
    method: str | Method = "xla",
) -> Integral:
    """The jit-compiled core of `integrate` over arrays.

    Args:
        images: (N, H, W, C) pixels of any real type (uint8 stays uint8 until it is sampled).
        cameras: batched (N,) cameras of the images (`T_world_camera`, intrinsics with width W, height H).
        view: the virtual camera (unbatched); its intrinsics set the output size (Hv, Wv).
        surface: a focal surface, or a batch of surfaces with a leading axis K on every leaf (a focal stack).
        alpha: optional (N, H, W) alpha in [0, 1].
        chunk: images sampled per loop step (static).
        method: a `Method` name (rules in `dispatch.pick`): "xla" (the default: the differentiable XLA
            sampler of the surface's kind, "plane" for a Plane and "points" otherwise, chosen without looking
            at values), "auto" (the fastest backend that applies, as in `integrate`), "plane" ("shift" where
            concrete inputs make every image a pure translation of the view, else one homography per image),
            "shift" (gather-free slices; only when every image is a pure translation of the view), "points"
            (per-pixel surface points projected into every image), "reference" (the original formulation,
            kept as the oracle for the others), "pallas" (the GPU kernel for planes, uint8 images without masks:
            JAX's Pallas form, or with PEEROPT_GPU_KERNEL=triton the same kernel in Triton through jax-triton)
            or "cpu" (a numba kernel on the host's cores for any surface, float32, with or without masks;
            concrete arrays only, needs numba). All give the same integral; all but "pallas" and "cpu" are
            differentiable in the poses, intrinsics and surface parameters.

    Returns:
        Integral with image (Hv, Wv, C) and weight (Hv, Wv), or (K, Hv, Wv, ...) for a batch of surfaces.
    """
    n, h, w, c = images.shape
    sampled = functools.cache(lambda: _source(jnp.asarray(images)))  # not made for the CPU kernels
    facts = Facts(
        plane=isinstance(surface, Plane),
        pallas_applies=lambda: (_pallas_available(sampled, alpha)
                                and is_concrete((images, cameras, view, surface, alpha))),
        cpu_applies=lambda: is_concrete(images) and _cpu_applies(images.shape, cameras, view, surface, alpha),
        check_cpu=lambda: _check_cpu(images, cameras, view, surface, alpha, h, w),
        is_shift=lambda: _is_shift(cameras, surface, view),
    )
    backend = pick(method, facts, type(surface).__name__)
    if backend is Backend.REFERENCE:
        return _integrate_reference(images, cameras, view, surface, alpha, chunk)
    if backend in (Backend.CPU, Backend.CPU_SHIFT):
        return _integrate_cpu(images, cameras, view, surface, alpha, backend is Backend.CPU_SHIFT)
    return _integrate_core(*sampled(), w, h, cameras, view, surface, alpha, chunk, backend.value)


@functools.cache
def _numba_installed() -> bool:
    return importlib.util.find_spec("numba") is not None


def _cpu_applies(images_shape, cameras, view, surface, alpha) -> bool:
    """Whether `integrate`'s "auto" takes the "cpu" kernel: the CPU backend, numba installed, concrete float32
    inputs, images of at least 2 x 2 pixels."""
    return (jax.default_backend() == "cpu" and _numba_installed() and images_shape[1] >= 2 and images_shape[2] >= 2
            and view.T_world_camera.rotation.dtype == jnp.float32 and is_concrete((cameras, view, surface, alpha)))


def _check_cpu(images, cameras, view, surface, alpha, height, width) -> None:
    if not is_concrete((images, cameras, view, surface, alpha)):
        raise ValueError("method 'cpu' runs on concrete arrays only (not under jit, vmap or grad)")
    if not _numba_installed():
        raise ValueError("method 'cpu' needs numba (pip install numba)")
    if height < 2 or width < 2:
        raise ValueError(f"method 'cpu' needs images of at least 2 x 2 pixels, got {height} x {width}")


@jax.default_matmul_precision("highest")
@eqx.filter_jit
def _plane_maps_of(cameras: Camera, view: Camera, surface: Plane):
    """Plane maps (..., N, 4, 3) of one plane or a batch of planes, float32, as `_integrate_one` computes them."""
    dtype = view.T_world_camera.rotation.dtype

    def one(s):
        n, d = _view_plane(s, view, dtype)
        return _kernels.plane_maps(cameras, view, n, d, dtype).astype(jnp.float32)

    return one(surface) if _surface_batch(surface) is None else jax.vmap(one)(surface)


@eqx.filter_jit
def _plane_hits(view: Camera, surface: Plane):
    """Hit masks (..., Hv, Wv) of one plane or a batch of planes, as `_integrate_one` computes them."""
    dtype = view.T_world_camera.rotation.dtype
    one = lambda s: _view_points(s, view, dtype)[1]
    return one(surface) if _surface_batch(surface) is None else jax.vmap(one)(surface)


def _plane_inputs(cameras: Camera, view: Camera, surface: Plane) -> tuple[np.ndarray, np.ndarray]:
    """Host plane maps (..., N, 4, 3) float32 and hit masks (..., Hv, Wv) of one plane or a batch of planes.

    The masks are all true, without computing them per pixel, when every corner ray of the view meets each
    plane in front of it with a margin (t = d / (n . r) is linear in the pixel up to the division by n . r,
    whose sign then holds over the whole view)."""
    maps = np.asarray(_plane_maps_of(cameras, view, surface))
    w, h = view.intrinsics.width, view.intrinsics.height
    nd, d, scale = _corner_rays(_host_layers(surface), view)
    clear = bool(np.all(np.abs(nd) > 1e-3 * scale) and np.all(d[:, None] / nd > 1e-3 * np.abs(d)[:, None]))
    if clear:
        return maps, np.ones(maps.shape[:-3] + (h, w), bool)
    return maps, np.asarray(_plane_hits(view, surface))


@jax.default_matmul_precision("highest")
@eqx.filter_jit
def _point_inputs(cameras: Camera, view: Camera, surface: Surface):
    """Point maps (N, 3, 4) float32, view-frame surface points (..., Hv, Wv, 3) and hit masks (..., Hv, Wv) of
    one surface or a batch, as `_integrate_one` computes them for the "points" path."""
    dtype = view.T_world_camera.rotation.dtype
    maps = _kernels.point_maps(cameras, view, dtype).astype(jnp.float32)
    one = lambda s: _view_points(s, view, dtype)
    pts, hit = one(surface) if _surface_batch(surface) is None else jax.vmap(one)(surface)
    return maps, pts.astype(jnp.float32), hit


def _integrate_cpu(images, cameras: Camera, view: Camera, surface: Surface, alpha, shift: bool = False) -> Integral:
    """The "cpu" backends: `cpu.plane_sums` (numba, every core) on the host images (N, H, W, C) as they are
    stored (`cpu.source` copies none of uint8 RGB, RGBA or values); `shift` (every image a pure translation of
    the view, see `choose_method`) takes the gather-free `cpu.shift_sums`, and a curved surface
    `cpu.point_sums` on its per-pixel points."""
    from . import cpu as _cpu  # imports numba: only when this path runs

    host = np.asarray(images)
    a = None if alpha is None else np.asarray(alpha, np.float32).reshape(host.shape[0], -1)
    images = _cpu.source(host, a)
    channels = host.shape[-1]
    if isinstance(surface, Plane):
        maps, hit = _plane_inputs(cameras, view, surface)
        batched = maps.ndim == 4
        sums = _cpu.shift_sums if shift else _cpu.plane_sums
        layers = [_cpu.normalise(sums(images, channels, m, h)) for m, h in (zip(maps, hit) if batched
                                                                            else [(maps, hit)])]
    else:
        maps, pts, hit = (np.asarray(x) for x in _point_inputs(cameras, view, surface))
        batched = hit.ndim == 3
        layers = [_cpu.normalise(_cpu.point_sums(images, channels, maps, p, h))
                  for p, h in (zip(pts, hit) if batched else [(pts, hit)])]
    if batched:
        return Integral(jnp.asarray(np.stack([x[0] for x in layers])), jnp.asarray(np.stack([x[1] for x in layers])))
    return Integral(jnp.asarray(layers[0][0]), jnp.asarray(layers[0][1]))


def _surface_batch(surface: Surface) -> int | None:
    """The leading batch size of a stacked surface, or None for a single one."""
    leaves = jax.tree_util.tree_leaves(surface)
    ranks = [jnp.ndim(x) for x in leaves]
    expected = _single_ranks(surface)
    if ranks == expected:
        return None
    if ranks == [r + 1 for r in expected]:
        return int(leaves[0].shape[0])
    raise SurfaceError(f"{type(surface).__name__}: parameters of ranks {ranks} are neither one surface nor a batch")


def _single_ranks(surface: Surface) -> list[int]:
    """The ranks of a single surface's leaves (vectors such as a normal are rank 1; a surface class may list
    them in `PARAMETER_RANKS`, as the height field does for its grid)."""
    vector_fields = {"normal", "center", "point", "axis"}
    names = [f for f in surface.__dataclass_fields__ if f != "frame"]
    ranks = getattr(type(surface), "PARAMETER_RANKS", {})
    return [ranks.get(n, 1 if n in vector_fields else 0) for n in names]


def stack_surfaces(surfaces: Sequence[Surface]) -> Surface:
    """Stack surfaces of one kind and frame into a batched surface (a leading axis on every parameter)."""
    kinds = {(type(s), s.frame) for s in surfaces}
    if len(kinds) != 1:
        raise SurfaceError(f"a focal stack needs surfaces of one kind and frame, got {sorted(map(str, kinds))}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *surfaces)


# ---------------------------------------------------------------------------------------- high-level API


_DEVICE_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


_CAMERA_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _device_pixels(recording: Recording):
    """Device copies of a recording's pixels, as the XLA and Pallas samplers read them, kept while the recording
    lives: (source, packed channels or 0). uint8 images are kept packed only. Made on first use: the CPU kernels
    read the host images and never ask for them."""
    got = _DEVICE_CACHE.get(recording)
    if got is None:
        images = recording.images
        if images.dtype == np.uint8 and images.shape[-1] <= 4:
            src, packed = _pack_to_device(images), images.shape[-1]
        else:
            src, packed = _source(jnp.asarray(images))
        got = (src, int(packed))
        _DEVICE_CACHE[recording] = got
    return got


def _device_cameras(recording: Recording) -> Camera:
    """`recording.cameras()`, kept while the recording lives."""
    got = _CAMERA_CACHE.get(recording)
    if got is None:
        got = _CAMERA_CACHE[recording] = recording.cameras()
    return got


def _device_arrays(recording: Recording):
    """(source, packed channels or 0, cameras): `_device_pixels` and `_device_cameras`."""
    return _device_pixels(recording) + (_device_cameras(recording),)


def _pack_to_device(images: np.ndarray, block: int = 8):
    """`_kernels.pack_pixels` of host uint8 images (N, H, W, C), sent a few images at a time as they are stored
    and packed on the device into a device array updated in place, so that the only full-size allocation is the
    packed copy itself. The last block ends at image N - 1 and may overlap the one before it (those rows are
    written again with the same words), so that every block has one shape.

    Why on the device: packing 300 x 1080^2 RGB with numpy on the host took 3.1-4.2 s on the 2-core VM, and a
    new recording's first `integrate` on an H100 took 3.7-3.9 s with every program compiled (BENCHMARKS.md); the
    bytes as stored are also 3/4 of the packed words to transfer."""
    n = images.shape[0]
    h, w = images.shape[1], images.shape[2]
    out = jnp.zeros((n, h * w), jnp.int32)
    block = max(1, min(int(block), n))
    for s in range(0, n, block):
        s = min(s, n - block)
        out = _put_packed(out, jnp.asarray(images[s:s + block]), s)
    return out


@functools.partial(jax.jit, donate_argnums=0)
def _put_packed(out, images, start):
    """`out` (N, H * W) int32 with rows start .. start + B - 1 replaced by the packed words of `images` (B, H, W,
    C) uint8."""
    return jax.lax.dynamic_update_slice(out, _kernels.pack_pixels(images), (start, 0))


def default_view(recording: Recording) -> Camera:
    """The virtual camera used when none is given: the middle image's camera (index N // 2)."""
    return _recorded_camera(recording, len(recording) // 2)


_VIEW_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _recorded_camera(recording: Recording, index: int) -> Camera:
    """`recording.camera(index)` made from the host arrays directly (one transfer, no device ops), and kept
    while the recording lives so that repeated integrals from one view cost nothing here."""
    i = recording._index(index)
    views = _VIEW_CACHE.setdefault(recording, {})
    cam = views.get(i)
    if cam is not None:
        return cam
    f64 = lambda a: float(np.asarray(a, np.float64)[i]) if np.ndim(a) else float(a)  # noqa: E731
    fx, fy, cx, cy = (f64(a) for a in (recording.fx, recording.fy, recording.cx, recording.cy))
    R = np.asarray(recording.rotation[i], np.float64)
    c = np.asarray(recording.translation[i], np.float64)
    leaves = jax.device_put(tuple(np.float32(x) for x in (fx, fy, cx, cy)) + (R.astype(np.float32),
                                                                             c.astype(np.float32)))
    intr = Intrinsics(*leaves[:4], recording.width, recording.height)
    cam = Camera(intr, Pose(leaves[4], leaves[5]))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    # The host copy of what the device holds (float32 values, as the kernels see them).
    _HOST_CAMERAS.put(cam, (K.astype(np.float32).astype(np.float64), R.astype(np.float32).astype(np.float64),
                            c.astype(np.float32).astype(np.float64)))
    views[i] = cam
    return cam


def resolve_view(recording: Recording, view: Camera | int | None) -> Camera:
    """A view given as None (the middle image), an image index, or a Camera."""
    if view is None:
        return default_view(recording)
    if isinstance(view, Camera):
        return view
    if isinstance(view, (int, np.integer)):
        return _recorded_camera(recording, int(view))
    raise TypeError(f"view must be None, an image index or a Camera, not {type(view).__name__}")


def _resolve_alpha(recording: Recording, alpha):
    if alpha is None:
        alpha = recording.masks
    if alpha is None or alpha is False:
        return None
    if not is_concrete(alpha):
        return alpha
    a = np.asarray(alpha, np.float32)
    expected = (len(recording), recording.height, recording.width)
    if a.shape != expected:
        raise MaskError(f"alpha has shape {a.shape}, expected {expected} (one mask per image)")
    if not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
        raise MaskError("alpha values must be finite and lie in [0, 1]")
    check_masks(a, recording.names)
    return jnp.asarray(a)


def _check_surface(surface: Surface, view: Camera) -> None:
    if not is_concrete((surface, view)):
        return
    surfaces = _host_layers(surface)
    for s in surfaces:
        s.validate()
    if all(isinstance(s, Plane) for s in surfaces) and np.all(_planes_seen_on_host(surfaces, view)):
        return  # every layer is seen (the exact test below decides the doubtful cases)
    # One compiled check for every layer, one transfer of K booleans.
    seen = np.asarray(_any_hit(surface, view)).reshape(-1)
    for k, s in enumerate(surfaces):
        if not bool(seen[k]):
            which = "" if len(surfaces) == 1 else f" (layer {k})"
            raise SurfaceError(
                f"{type(s).__name__}{which} {s.parameters()} is behind the view or missed by all of its rays"
            )


@eqx.filter_jit
def _any_hit(surface: Surface, view: Camera):
    one = lambda s: jnp.any(surface_points(s, view)[1])
    return one(surface)[None] if _surface_batch(surface) is None else jax.vmap(one)(surface)


def _default_chunk() -> int:
    return 1 if jax.default_backend() == "cpu" else 10


def integrate(
    recording: Recording,
    surface: Surface,
    view: Camera | int | None = None,
    *,
    alpha=None,
    chunk: int | None = None,
    method: str | Method = "auto",
    reduce: str = "mean",
    trim: float = 0.2,
) -> Integral:
    """Integrate a recording on a focal surface as seen from a virtual camera.

    Args:
        recording: the posed images.
        surface: the focal surface (frame "view" is the virtual camera's frame).
        view: the virtual camera: None for the middle image's camera, an image index, or a Camera (any pose,
            field of view and size).
        alpha: (N, H, W) alpha in [0, 1] per image pixel; None uses the recording's masks (if any), False
            ignores them.
        chunk: images per loop step (default: 1 on the CPU, 10 on accelerators).
        method: a `Method` name (see `integrate_arrays`; rules in `dispatch.pick`). "auto", the default, runs
            the fastest backend that applies: on a GPU the forward-only "pallas" kernel for concrete planar
            integrals of uint8 images without masks; on the CPU the forward-only "cpu" kernel (numba, every
            core) for concrete integrals; else "shift" when the plane makes every image a pure translation of
            the view, "plane" for other planes and "points" for curved surfaces (`choose_method` tells which).
            Traced (differentiated) calls always run a differentiable path.
        reduce: "mean" (the alpha-weighted mean, every backend), or "median" / "trimmed" (the median, or the
            mean after dropping the lowest and highest `trim` of each pixel's samples): robust to occluders
            left in a minority of the views; points path, tiled over view rows (`robust`), weight = the number
            of samples with alpha >= 1/2.
        trim: the fraction dropped at each end by reduce="trimmed", in [0, 0.5).

    Returns:
        Integral(image (Hv, Wv, C) float32 in the images' units, weight (Hv, Wv)).

    Raises:
        SurfaceError: invalid parameters, or a surface behind the view / missed by every ray.
        MaskError: alpha of the wrong shape or range, or a mask that removes every pixel of an image.
    """
    _check_reduce(reduce, trim, method, surface)
    cam_view = resolve_view(recording, view)
    _check_surface(surface, cam_view)
    a = _resolve_alpha(recording, alpha)
    chunk = chunk or _default_chunk()
    cameras = _device_cameras(recording)
    h, w = recording.height, recording.width
    if reduce != "mean":
        src, packed = _device_pixels(recording)
        return _integrate_robust(src, packed, w, h, cameras, cam_view, surface, a, jnp.float32(trim),
                                 reduce=reduce, tile_rows=ROBUST_TILE_ROWS)
    facts = Facts(
        plane=isinstance(surface, Plane),
        pallas_applies=lambda: (_pallas_available(lambda: _device_pixels(recording), a)
                                and is_concrete((surface, cam_view, a))),
        cpu_applies=lambda: _cpu_applies(recording.images.shape, cameras, cam_view, surface, a),
        check_cpu=lambda: _check_cpu(None, cameras, cam_view, surface, a, h, w),
        is_shift=lambda: _is_shift(recording, surface, cam_view),
        # One plane or a stack: at 300 x 1080^2 on an H200 (alternated rounds) the gather-free core took 2.16-2.55
        # against 2.64-2.72 ms, the whole call (this test included) 3.28 against 3.34 ms (medians), a 10-layer
        # stack 19.2 against 22.5 ms (BENCHMARKS.md).
        pallas_shift=lambda: _parallel_cameras(recording, cam_view) and _is_shift(recording, surface, cam_view),
    )
    backend = pick(method, facts, type(surface).__name__)
    if backend is Backend.REFERENCE:
        return _integrate_reference(jnp.asarray(recording.images), recording.cameras(), cam_view, surface, a, chunk)
    if backend in (Backend.CPU, Backend.CPU_SHIFT):
        # The host images as they are: no device copy of the pixels is made for the CPU kernels.
        return _integrate_cpu(recording.images, cameras, cam_view, surface, a, backend is Backend.CPU_SHIFT)
    src, packed = _device_pixels(recording)
    return _integrate_core(src, packed, w, h, cameras, cam_view, surface, a, chunk, backend.value)


def focal_stack(
    recording: Recording,
    surfaces_or_distances,
    view: Camera | int | None = None,
    *,
    alpha=None,
    chunk: int | None = None,
    method: str | Method = "auto",
) -> Integral:
    """Integrals on K surfaces in one pass over the images.

    Args:
        surfaces_or_distances: K distances (metres, fronto-parallel view planes), a list of surfaces of one
            kind, or an already stacked surface.

    Returns:
        Integral with image (K, Hv, Wv, C) and weight (K, Hv, Wv).
    """
    s = surfaces_or_distances
    if isinstance(s, Surface):
        stacked = s
    else:
        items = list(s)
        if not items:
            raise SurfaceError("a focal stack needs at least one surface or distance")
        if all(isinstance(x, Surface) for x in items):
            stacked = stack_surfaces(items)
        else:
            # Plane.at_distance(d) for every d, made on the host (two transfers, no device ops).
            d = np.asarray(jax.device_get(items), np.float32).reshape(-1)
            normals = np.zeros((d.size, 3), np.float32)
            normals[:, 2] = 1.0
            stacked = Plane(jnp.asarray(normals), jnp.asarray(d), frame="view")
    if _surface_batch(stacked) is None:
        stacked = jax.tree.map(lambda x: x[None], stacked)
    return integrate(recording, stacked, view, alpha=alpha, chunk=chunk, method=method)


def pinhole_view(
    recording: Recording, index: int, view: Camera | int | None = None, surface: Surface | None = None
) -> Integral:
    """One recorded image alone, reprojected to `view` through `surface` (the reference tool's pinhole mode).

    With `view` None (or equal to `index`) and no surface, the image itself is returned with weight 1.
    """
    i = recording._index(index)
    if surface is None:
        if view is not None and not (isinstance(view, (int, np.integer)) and int(view) % len(recording) == i):
            raise SurfaceError("reprojecting an image to another view needs a focal surface")
        img = jnp.asarray(recording.images[i], jnp.float32)
        return Integral(img, jnp.ones(img.shape[:2], jnp.float32))
    one = recording.subset([i])
    alpha = None if recording.masks is None else recording.masks[i : i + 1]
    return integrate(one, surface, resolve_view(recording, view), alpha=alpha if alpha is not None else False)


def view_camera(
    T_world_view: Pose, width: int, height: int, fov_deg: float | None = None, intrinsics: Intrinsics | None = None
) -> Camera:
    """A virtual camera at `T_world_view` with either a field of view or explicit intrinsics."""
    from .._geometry.cameras import pinhole_from_fov

    if intrinsics is None:
        if fov_deg is None:
            raise ValueError("give fov_deg or intrinsics")
        intrinsics = pinhole_from_fov(fov_deg, width, height)
    return Camera(intrinsics, T_world_view)
