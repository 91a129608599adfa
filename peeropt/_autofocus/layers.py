"""The scene's depth layers from cross-view consistency (module docstring of `peeropt._autofocus.search`,
the "layers" search).

Why: a synthetic-aperture integral is sharp on every surface the views see, and occluders in front of the
target (leaves, bars) are usually sharper and of higher contrast than the target, so the peaks of a sharpness
curve are mostly the occluders' (on the independent evaluation set the sharpness search returned an occluder
layer for three quarters of the scenes). Consistency asks another question per pixel: do the views agree on
what lies at this depth? Behind a partial occluder some views still see the target, so a robust agreement
finds the target along rays the occluder covers in the view, and it is normalised per pixel, so a faint target
counts as much as a bright occluder.

The images are read at up to `LAYER_SOURCE_PIXELS` pixels (512 x 512) and the view's pixels on a strided grid
(`strided_view`, at most `LAYER_PIXELS` of them): a faint target's dip is in its fine detail, which a
downsampling to the evaluated pixels averaged away (the 100 tuning scenes: 58 -> 75 within the depth of field).
For each sweep plane and each evaluation-view pixel, the samples of up to `MAX_VIEWS` views (grey, each view
scaled to the middle view's median and spread: exposure changes drop out; blurred by `BLUR` px so that the
bilinear taps do not change the noise from plane to plane) are sorted and the *tight spread* is taken: the
smallest range of `FRACTION` of the valid samples (at least 3). On a surface the views that see it agree to the
noise; elsewhere they sample different points. The spreads are averaged over `AGGREGATE_PX` square windows of
pixels (`aggregate_spreads`). Per pixel, a plane is a *dip* when its spread is a local minimum
along the sweep and lower than both planes `DIP_PX` pixels of disparity away; the dip's depth relative to the
lower of those two is the pixel's vote (0 to 1). The mean vote over the pixels is the sweep's curve; a layer is
a local maximum of it at least `MIN_SIGNIFICANCE` robust standard deviations (1.4826 MAD) above the curve's
median (barely significant, weak ones are left out: `marginal`). Layers within `SURFACE_PX` of disparity of
each other are one surface (`surfaces`), represented by its
most significant layer. The target is the farthest surface with at least `INFINITY_PX` of disparity across the
aperture; the nearer ones are taken for occluders. Content fixed in the image (a burnt-in stamp, a watermark,
dead pixels) agrees best on the plane at infinity (for parallel cameras), so layers nearer to it than
`INFINITY_PX` are taken only when there is no other.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._integrate import xla as _kernels
from .._integrate.api import _numba_installed, _view_points
from .._integrate.robust import _samples
from .._io.grey import channel_mean
from .._threads import each_index
from .sweep import sweep_plane

__all__ = ["Layer", "LayerSweep", "MAX_VIEWS", "FRACTION", "BLUR", "DIP_PX", "STEP_PX", "MIN_SIGNIFICANCE",
           "consistency_source", "sort_rows", "tight_spread", "spread_planes", "spread_method", "sweep_spreads",
           "aggregate_spreads", "dip_votes", "marginal", "find_layers", "aliases", "strided_view",
           "view_frame_planes", "layer_sweep", "surfaces", "choose_layer", "with_roles", "polish_layer"]

MAX_VIEWS = 30  # views whose samples are compared (evenly spaced over the recording, the view's image kept)
FRACTION = 0.25  # the tight spread covers this fraction of a pixel's valid samples (an occluder may hide 75 %)
BLUR = 0.7  # Gaussian blur (px) of the consistency images
DIP_PX = 2.0  # a dip is lower than the planes this many pixels of disparity away on both sides
STEP_PX = 0.5  # plane step of the layer sweep (px of disparity across the aperture at the source's resolution)
POLISH_STEP_PX = 0.25  # plane step of the polish (full-resolution px)
MIN_SIGNIFICANCE = 3.7  # a layer's vote peak above the curve's median, in robust standard deviations
# (3 until the sweep sampled the images at up to 512 x 512 with more planes: false layers at 3.4-3.6 sd behind
# the demo's target with VDVI masks and on F0; 3.7 leaves the 100 tuning scenes' choices before the polish
# at 73, 4 took them to 72)
MIN_VOTE_RATIO = 1.25  # ... and at least this multiple of the median vote
LAYER_PIXELS = 128 * 128  # evaluation-view pixels of the layer sweep (a strided grid of the source's, below)
LAYER_SOURCE_PIXELS = 512 * 512  # the images the layer sweep samples are downsampled to at most this many pixels
AGGREGATE_PX = 5  # the spreads are averaged over windows of this many pixels square before the dips
ALIAS_RATIO = 5.0  # a layer this many times weaker than another may be its alias (`aliases`) ...
ALIAS_TOL_PX = 0.1  # ... when every view's shift between the two planes is this close to a half pixel multiple
MARGINAL_SIGNIFICANCE = 4.0  # a layer below this significance ...
MARGINAL_RATIO = 0.1  # ... and this fraction of the strongest layer's vote is left out (`marginal`)
INFINITY_PX = 2.0  # layers with less disparity across the aperture (full-resolution px) are "at infinity"
SURFACE_PX = 1.0  # layers this close in disparity (full-resolution px) form one surface (`surfaces`)
SPREAD_BATCHING = "map"  # how `spread_planes` runs a batch of planes on the XLA path ("map" or "vmap")
SPREAD_METHOD: str | None = None  # the spreads' path when a call names none (`sweep_spreads`); None: by backend


@dataclasses.dataclass(frozen=True)
class Layer:
    """A depth layer of the scene: a peak of the consistency vote curve.

    Attributes:
        index: the plane's index in the layer sweep.
        distance: the plane's distance (m along the view axis at the ROI centre; for world planes the depth
            there).
        disparity_px: its disparity across the aperture, in full-resolution pixels.
        vote: the mean vote there (the fraction of pixels agreeing on it, weighted by how sharply).
        significance: the vote's height above the curve's median in robust standard deviations.
        role: "target" (the chosen layer), "occluder" (nearer than the target), "infinity" (less than
            `INFINITY_PX` of disparity: image-fixed content or a surface beyond the depth of field) or "beyond"
            (farther than the target, when a rule other than "farthest" chose it).
        method: the detector that found it: "consistency" (this module's vote) or "split" (the split-aperture
            agreement, `peeropt._autofocus.split`).
    """

    index: int
    distance: float
    disparity_px: float
    vote: float
    significance: float
    role: str = "occluder"
    method: str = "consistency"

    def to_dict(self) -> dict:
        return {"index": self.index, "distance": self.distance, "disparity_px": self.disparity_px,
                "vote": self.vote, "significance": self.significance, "role": self.role, "method": self.method}

    @classmethod
    def from_dict(cls, d: dict) -> Layer:
        return cls(index=int(d["index"]), distance=float(d["distance"]), disparity_px=float(d["disparity_px"]),
                   vote=float(d["vote"]), significance=float(d["significance"]), role=str(d["role"]),
                   method=str(d.get("method", "consistency")))


@dataclasses.dataclass(frozen=True)
class LayerSweep:
    """The vote curve of a layer sweep: `u` (K,) inverse distances near to far, `votes` (K,), `significance`
    (K,) (votes above the median in robust standard deviations) and the layers found, nearest first."""

    u: np.ndarray
    votes: np.ndarray
    significance: np.ndarray
    layers: tuple[Layer, ...]
    evaluations: int


def sweep_views(n: int, view_index: int | None, max_views: int = MAX_VIEWS) -> np.ndarray:
    """The indices of the images a consistency sweep compares: all `n` when at most `max_views` + 1, else
    `max_views` evenly spaced over the recording and the view's own image (`view_index`; the middle one when
    None). A selection is kept whole when chosen again (`sweep_views(len(use), ...)` of its own `use`, as the
    layers search's subset is): it has at most `max_views` + 1 images."""
    if n <= max_views + 1:
        return np.arange(n)
    ref = n // 2 if view_index is None else int(view_index)
    return np.unique(np.concatenate([np.round(np.linspace(0, n - 1, max_views)).astype(int), [ref]]))


def _read_views(images, use, a_full, x0s, y0s, w: int, h: int):
    """(grey (M, h, w) float32: the windows (x0s, y0s, w, h) of the images `use` as channel means, med (M,),
    mad (M,) > 0: each image's median and MAD over every `every`-th pixel of the whole image (at least 65536 of
    them: as exact for the exposure match, a quarter of the time for 512 x 512 images), over the pixels whose
    alpha `a_full` (M, H * W) reaches 1/2 when given).

    Per image on every core (`each_index`): at 300 x 1080^2 the medians alone took 0.2 s of a 0.53 s warm search
    on one core of a GPU machine (BENCHMARKS.md). The results are those of one loop, bit for bit."""
    H, W = int(images.shape[1]), int(images.shape[2])
    every = max(1, (H * W) // 65536)
    m = len(use)
    grey = np.empty((m, h, w), np.float32)
    kept = [np.empty(0, np.float32)] * m  # each view's kept subsample

    def read(j):
        img = np.asarray(images[int(use[j])]).reshape(H, W, -1)
        f = channel_mean(img.reshape(H * W, -1)[::every])
        kept[j] = f if a_full is None else f[a_full[j].reshape(-1)[::every] >= 0.5]
        x0, y0 = int(x0s[j]), int(y0s[j])
        grey[j] = channel_mean(img[y0:y0 + h, x0:x0 + w])

    each_index(read, m)
    meds, mads = [0.0] * m, [0.0] * m

    def median(j):
        if kept[j].size:
            meds[j] = np.median(kept[j])

    def spread(j):
        if kept[j].size:
            mads[j] = np.median(np.abs(kept[j] - med[j]))

    each_index(median, m)
    med = np.array(meds)
    each_index(spread, m)
    mad = np.array(mads)
    return grey, med, np.where(mad > 0, mad, 1.0)


def consistency_source(images, alpha, view_index: int | None, max_views: int = MAX_VIEWS, crops=None):
    """(src (M, h * w, 1) float32, alpha (M, h * w) or None, the image indices used) of the consistency
    sweep: grey, each image's median and MAD matched to the view's image (the middle one when the view is
    not an image), values in units of the view image's 0.5-99.5 % range, blurred by `BLUR` px.

    `crops`: None (whole images) or (x0 (M,), y0 (M,), w, h), a window of each used image (`source_crops`):
    the values are those of the window only, the exposure statistics still those of the whole images."""
    n = images.shape[0]
    ref = n // 2 if view_index is None else int(view_index)
    use = sweep_views(n, view_index, max_views)
    H, W = int(images.shape[1]), int(images.shape[2])
    if crops is None:
        x0s, y0s, w, h = np.zeros(len(use), int), np.zeros(len(use), int), W, H
    else:
        x0s, y0s, w, h = crops
    # Only the views used are read, one at a time (a full-resolution polish of 300 images of 1080 x 1080 spent
    # most of its time converting and stacking whole arrays).
    a_full = None if alpha is None else np.asarray(alpha if len(use) == n else alpha[use], np.float32)
    grey, med, mad = _read_views(images, use, a_full, x0s, y0s, w, h)
    r = int(np.flatnonzero(use == ref)[0]) if ref in use else len(use) // 2
    ref_whole = channel_mean(np.asarray(images[int(use[r])]).reshape(H, W, -1))

    def matched(j, values):  # view j's grey with the median and MAD of the reference view
        return (values - np.float32(med[j])) * np.float32(mad[r] / mad[j]) + np.float32(med[r])

    ref_grey = matched(r, ref_whole)
    keep_r = np.ones((H, W), bool) if a_full is None else a_full[r].reshape(H, W) >= 0.5
    ref_vals = ref_grey[keep_r] if keep_r.any() else ref_grey.ravel()
    lo, hi = np.percentile(ref_vals, [0.5, 99.5])
    span = max(float(hi - lo), 1e-12)
    lo32, scale = np.float32(lo), np.float32(1.0 / span)

    def blurred(j):
        grey[j] = cv2.GaussianBlur((matched(j, grey[j]) - lo32) * scale, (0, 0), BLUR)

    each_index(blurred, len(use))
    src = jnp.asarray(grey.reshape(len(use), -1, 1))
    if a_full is None:
        return src, None, use
    a = np.stack([a_full[j].reshape(H, W)[int(y0s[j]):int(y0s[j]) + h, int(x0s[j]):int(x0s[j]) + w]
                  for j in range(len(use))])
    return src, jnp.asarray(a.reshape(len(use), -1)), use


def sort_rows(x):
    """`x` (N, ...) sorted along axis 0: a bitonic sorting network for N <= 64 (padded to a power of two), one
    whole-array step per stage (the pairs i, i ^ j of every stage are the two halves of a reshape, so each stage is
    one elementwise minimum, maximum and select over all rows), `jnp.sort` beyond. On the CPU XLA's sort of 30
    values per pixel took about 15 x longer than the network (the layers search's main cost); the network as
    single-row operations (240 compare-exchanges for 32 rows) took 4 x longer to compile and 8 x longer to run
    than the stages inside the tight spread."""
    n = x.shape[0]
    if n > 64 or n < 2:
        return jnp.sort(x, axis=0)
    m = 1 << (n - 1).bit_length()
    rest = x.shape[1:]
    if m > n:
        x = jnp.concatenate([x, jnp.full((m - n, *rest), jnp.finfo(x.dtype).max, x.dtype)])
    k = 2
    while k <= m:
        j = k // 2
        while j > 0:
            pairs = x.reshape(m // (2 * j), 2, j, *rest)  # pairs[a, 0, c] and pairs[a, 1, c]: rows i and i ^ j
            lo, hi = jnp.minimum(pairs[:, 0], pairs[:, 1]), jnp.maximum(pairs[:, 0], pairs[:, 1])
            i = np.arange(m // (2 * j))[:, None] * 2 * j + np.arange(j)[None, :]  # the lower row of each pair
            up = jnp.asarray(((i & k) == 0).reshape(m // (2 * j), j, *(1,) * len(rest)))  # ascending blocks
            x = jnp.stack([jnp.where(up, lo, hi), jnp.where(up, hi, lo)], axis=1).reshape(m, *rest)
            j //= 2
        k *= 2
    return x[:n]


CROP_MARGIN_PX = 6  # a source window reaches this far beyond its samples: the blur's kernel (3 px) and the taps
CROP_BUCKET_PX = 64  # source windows are multiples of this size (or the image's)


def source_crops(cameras, view, planes, width: int, height: int, margin: int = CROP_MARGIN_PX):
    """(x0 (M,), y0 (M,), w, h): for each of the M batched `cameras`, the window of its (height x width) image
    that holds every sample of the `view` on the planes between the two of `planes` (a `Plane` batched over 2:
    a sweep's first and last; a view pixel's image point moves along a line between them), with `margin`
    pixels around it, all windows of one size; None when a corner of the view misses a plane or lies behind a
    camera, or when the windows would not be smaller than the images."""
    from .spread_cpu import sweep_planes_np

    vw, vh = int(view.intrinsics.width), int(view.intrinsics.height)
    maps, hit = sweep_planes_np(cameras, view, planes, vw, vh)
    corners = np.array([[0.0, vw - 1.0, 0.0, vw - 1.0], [0.0, 0.0, vh - 1.0, vh - 1.0], [1.0] * 4])
    if not (hit[:, 0, 0] & hit[:, 0, -1] & hit[:, -1, 0] & hit[:, -1, -1]).all():
        return None
    q = maps.astype(np.float64) @ corners  # (2, M, 4, 4)
    if not (np.all(q[:, :, 2] > 0) and np.all(q[:, :, 3] > 0)):
        return None
    u, v = q[:, :, 0] / q[:, :, 2], q[:, :, 1] / q[:, :, 2]
    lo_u = np.clip(np.floor(u.min(axis=(0, 2))) - margin, 0, width).astype(int)
    hi_u = np.clip(np.ceil(u.max(axis=(0, 2))) + margin + 1, 0, width).astype(int)
    lo_v = np.clip(np.floor(v.min(axis=(0, 2))) - margin, 0, height).astype(int)
    hi_v = np.clip(np.ceil(v.max(axis=(0, 2))) + margin + 1, 0, height).astype(int)
    # Sizes rounded up to multiples of CROP_BUCKET_PX: the compiled sweep (XLA) is reused across nearby views
    # and distances instead of being compiled for every window size.
    w, h = (min(size, -(-max(2, int((hi - lo).max())) // CROP_BUCKET_PX) * CROP_BUCKET_PX)
            for size, hi, lo in ((width, hi_u, lo_u), (height, hi_v, lo_v)))
    if w * h >= 0.8 * width * height:
        return None
    return np.clip(lo_u, 0, width - w), np.clip(lo_v, 0, height - h), w, h


def _take_cameras(cameras, use, n: int):
    """The cameras of images `use` of a batch of n, gathered on the host (small arrays; an eager device gather
    per leaf cost about 30 ms each on the CPU)."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[use]) if getattr(x, "ndim", 0) and x.shape[0] == n
                        else x, cameras)


def _cropped_cameras(cams, crops):
    """`cams` (M batched) seeing the windows `crops` of their images: principal points moved, the window's size."""
    from .._geometry.cameras import Camera, Intrinsics

    x0, y0, w, h = crops
    intr = cams.intrinsics
    m = len(x0)
    fx, fy, cx, cy = (np.broadcast_to(np.asarray(v, np.float64), (m,)) for v in (intr.fx, intr.fy, intr.cx, intr.cy))
    return Camera(Intrinsics(jnp.asarray(fx, jnp.float32), jnp.asarray(fy, jnp.float32),
                             jnp.asarray(cx - x0, jnp.float32), jnp.asarray(cy - y0, jnp.float32), w, h),
                  cams.T_world_camera)


def _sweep_inputs(images, alpha, cameras, view_index, view=None, u_range=None, aux=None, kind: str = "plane"):
    """(src, alpha, the cameras of the views used, h, w) of a consistency sweep (`consistency_source`); with the
    `view` and the sweep's first and last inverse distance `u_range` (and its `aux`, `kind`), of the windows of
    the images the sweep samples (`source_crops`), when they are smaller than the images."""
    n = images.shape[0]
    use = sweep_views(n, view_index)
    cams = cameras if len(use) == n else _take_cameras(cameras, use, n)
    H, W = int(images.shape[1]), int(images.shape[2])
    crops = None
    if u_range is not None and view is not None:
        planes = _batch_planes(np.asarray(u_range, np.float32), aux, kind=kind)
        crops = source_crops(cams, view, planes, W, H)
    src, a, use = consistency_source(images, alpha, view_index, crops=crops)
    if crops is None:
        return src, a, cams, H, W
    return src, a, _cropped_cameras(cams, crops), crops[3], crops[2]


def tight_spread(values, valid, fraction: float = FRACTION):
    """The smallest range of max(3, ceil(fraction x count)) of the valid samples along axis 0 of `values`
    (N, ...); NaN where fewer than 3 samples are valid."""
    n = values.shape[0]
    big = jnp.asarray(jnp.finfo(values.dtype).max, values.dtype)
    s = sort_rows(jnp.where(valid, values, big))
    count = jnp.sum(valid, axis=0)
    k = jnp.maximum(3, jnp.ceil(fraction * count).astype(jnp.int32))
    rank = lax.broadcasted_iota(jnp.int32, s.shape, 0)
    top = jnp.take_along_axis(s, jnp.clip(rank + k[None] - 1, 0, n - 1), axis=0)
    spread = jnp.where(rank + k[None] <= count[None], top - s, jnp.inf)
    return jnp.where(count >= 3, jnp.min(spread, axis=0), jnp.nan)


@functools.partial(jax.jit, static_argnames=("kind", "width", "height", "batching"))
@jax.default_matmul_precision("highest")
def spread_planes(src, alpha, cameras, view, inv_distances, aux, *, kind: str, width: int, height: int,
                  batching: str = "map"):
    """Tight spreads (B, h_v, w_v) of the planes at inverse distances (B,) ("plane": fronto-parallel at
    1 / u; "world-plane": Z = cz + g / u); `batching`: the planes one after the other ("map") or all at once
    ("vmap": B times the memory, fewer and larger kernels)."""
    dtype = jnp.float32
    maps = _kernels.point_maps(cameras, view, dtype)

    def one(u):
        pts, hit = _view_points(sweep_plane(kind, u, aux), view, dtype)
        values, valid = _samples(src, 0, maps, pts, hit, width, height, alpha, dtype)
        return tight_spread(values[:, 0], valid)

    return jax.vmap(one)(inv_distances) if batching == "vmap" else lax.map(one, inv_distances)


@functools.partial(jax.jit, static_argnames=("kind",))
def _batch_planes_padded(inv_distances, aux, *, kind: str):
    return jax.vmap(lambda u: sweep_plane(kind, u, aux))(inv_distances)


def _batch_planes(inv_distances, aux, *, kind: str):
    """The sweep planes (a Plane batched on every leaf, numpy leaves) at inverse distances (B,), computed padded
    to a multiple of 16 planes so that every count (a sweep's last batch, the alias test's few layers) reuses one
    compilation (each new count took about 75 ms to compile on the CPU), then cut on the host, where the callers
    read them."""
    u = np.asarray(inv_distances, np.float32).reshape(-1)
    n = len(u)
    padded = np.concatenate([u, np.full(-n % 16, u[-1] if n else 1.0, np.float32)])
    planes = jax.device_get(_batch_planes_padded(jnp.asarray(padded), aux, kind=kind))
    return jax.tree.map(lambda x: x[:n], planes)


def spread_method(method: str | None = None) -> str:
    """The path of `sweep_spreads`: `method` ("cpu" or "xla") when given, else `SPREAD_METHOD` when set, else
    "cpu" when JAX runs on the CPU and numba is installed, and "xla" otherwise."""
    if method is None:
        method = SPREAD_METHOD or ("cpu" if jax.default_backend() == "cpu" and _numba_installed() else "xla")
    if method not in ("cpu", "xla"):
        raise ValueError(f"method must be 'cpu', 'xla' or None, got {method!r}")
    return method


def sweep_spreads(src, alpha, cameras, view, u: np.ndarray, aux: dict, *, kind: str, width: int, height: int,
                  batch: int = 16, progress: bool = False, method: str | None = None) -> np.ndarray:
    """Tight spreads (K, h_v, w_v) (numpy) of the planes at inverse distances `u` (K,), `batch` planes at a time.

    `method`: "xla" (`spread_planes`, compiled for one batch shape: the last batch is padded), "cpu" (the numba
    kernel `spread_cpu.plane_spreads` over host arrays, several times faster on the CPU, where XLA's gathers
    are slow; needs numba) or None (the default: `spread_method`). Both give the same spreads to
    float32 rounding (tests/test_layers.py)."""
    method = spread_method(method)
    n = len(u)
    n_batches = math.ceil(n / batch)
    chunks = range(n_batches)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc=f"layers {n} planes", unit="batch")
    out = []
    if method == "cpu":
        from .spread_cpu import plane_spreads, sweep_planes_np

        values = np.asarray(src)[..., 0]
        a = None if alpha is None else np.asarray(alpha)
        hv, wv = int(view.intrinsics.height), int(view.intrinsics.width)
        for b in chunks:
            planes = _batch_planes(u[b * batch:(b + 1) * batch], aux, kind=kind)
            maps, hit = sweep_planes_np(cameras, view, planes, wv, hv)
            out.append(plane_spreads(values, a, maps, hit, width, height, FRACTION))
        return np.concatenate(out)
    padded = np.concatenate([u, np.full(n_batches * batch - n, u[-1])]).astype(np.float32)
    for b in chunks:
        # Device arrays, read back once at the end: the batches are dispatched without waiting for each other.
        out.append(spread_planes(src, alpha, cameras, view, jnp.asarray(padded[b * batch:(b + 1) * batch]), aux,
                                 kind=kind, width=width, height=height, batching=SPREAD_BATCHING))
    return np.concatenate(jax.device_get(out))[:n]


def aggregate_spreads(spreads: np.ndarray, window: int = AGGREGATE_PX, out: np.ndarray | None = None
                      ) -> np.ndarray:
    """The spreads (K, h, w) averaged over `window` x `window` pixels per plane, over the valid (finite) ones;
    NaN where the pixel's own spread is (it votes nowhere, as before). `out`: the array (K, h, w) float32 to write
    into (it may be `spreads` itself), else a new one.

    Why: one pixel's spread curve is noisy where the target's texture is faint beside the noise (its dip at the
    target is of the size of the curve's plane-to-plane noise), and neighbouring pixels of a surface dip at the
    same plane: averaging their costs first (as stereo matching aggregates its cost volume) lets the common dip
    stand out. On the 100 tuning scenes the layer chosen before the polish was within 1 px in 48 scenes
    without it and in 52-54 with windows of 3, 5 and 9 px, at every threshold tried (docs/autofocus_eval.md).

    Plane by plane, with temporaries of one plane: on the CPU, the first touch of a large new array costs more
    than the filtering (about 0.15 s per 36 MB on the 2-core VM; 545 planes of 128 x 128 took 0.56 s with
    whole-volume temporaries, most of a layers search's overhead)."""
    t = np.asarray(spreads, np.float32)
    if out is None:
        out = np.empty_like(t)
    if window <= 1:
        out[...] = t
        return out
    size = (int(window), int(window))
    zero, half, nan = np.float32(0.0), np.float32(0.5), np.float32(np.nan)
    for j in range(t.shape[0]):
        ok = np.isfinite(t[j])
        total = cv2.boxFilter(np.where(ok, t[j], zero), -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
        count = cv2.boxFilter(ok.astype(np.float32), -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
        out[j] = np.where(ok, total / np.maximum(count, half), nan)
    return out


def dip_votes(spreads: np.ndarray, k: int) -> np.ndarray:
    """The mean vote (K,) of the pixels' spread curves `spreads` (K, ...): at a plane where a pixel's spread is
    a local minimum and lower than the planes `k` steps away (one side at the ends), the vote is
    1 - spread / (the lower of those two + 1e-3). NaN spreads (too few samples) vote nowhere. Computed on the
    host by a numba kernel (`spread_cpu.dip_votes_cpu`; numpy's version of the same, kept for a machine without
    numba, took 0.2-0.8 s for 256 planes of 128 x 128 pixels, most of a warm layers search on the CPU)."""
    if _numba_installed():
        from .spread_cpu import dip_votes_cpu

        return dip_votes_cpu(spreads, k)
    T = np.asarray(spreads, np.float64)
    n = T.shape[0]
    near = np.full_like(T, np.nan)
    far = np.full_like(T, np.nan)
    if n > k:
        near[k:] = T[:-k]
        far[:-k] = T[k:]
    nb = np.fmin(near, far)
    with np.errstate(invalid="ignore"):
        local = np.zeros_like(T, bool)
        local[1:-1] = (T[1:-1] <= T[:-2]) & (T[1:-1] <= T[2:])
        rel = (nb - T) / (nb + 1e-3)
        v = np.where(local & (rel > 0), rel, 0.0)
    v = np.nan_to_num(v, nan=0.0)
    return v.reshape(n, -1).mean(axis=1)


def marginal(votes: np.ndarray, significance: np.ndarray, idx: list[int],
             min_significance: float = MARGINAL_SIGNIFICANCE, ratio: float = MARGINAL_RATIO) -> set[int]:
    """The layers of `idx` (plane indices) that are barely significant beside the strongest: below
    `min_significance` robust sd and below `ratio` x the strongest layer's vote.

    Why: with many sweep planes the vote curve's noise makes a few weak maxima just above the threshold; one
    behind the target is taken by the farthest rule (the demo scene at 300 x 1080^2: a layer at 33 m, 3.8 sd,
    0.07 x the 4 m target's vote). Real targets behind occluders can be weak beside the occluders (0.03 x on
    the tuning scenes) but are then clearly significant; on the 100 tuning scenes' stored layers the rule
    leaves the count within 1 px before the polish unchanged (73; with 0.05 x: 72, with 6 sd: 69)."""
    if not idx:
        return set()
    top = max(float(votes[i]) for i in idx)
    return {i for i in idx if significance[i] < min_significance and votes[i] < ratio * top}


def strided_view(view, stride: int):
    """The view's pixels every `stride` pixels in both directions, the grid centred in the view: a camera
    whose pixel (i, j) is the view's pixel (o_x + stride i, o_y + stride j), exactly (no resampling)."""
    intr = view.intrinsics
    stride = int(stride)
    if stride <= 1:
        return view
    w, h = max(1, (intr.width - 1) // stride + 1), max(1, (intr.height - 1) // stride + 1)
    ox, oy = ((intr.width - 1) - stride * (w - 1)) // 2, ((intr.height - 1) - stride * (h - 1)) // 2
    values = (intr.fx, intr.fy, intr.cx, intr.cy)
    stride_of = _strided if all(isinstance(a, jax.Array) for a in values) else _strided.__wrapped__
    return type(view)(type(intr)(*stride_of(*values, stride, ox, oy), w, h), view.T_world_camera)


@jax.jit
def _strided(fx, fy, cx, cy, stride, ox, oy):
    """`strided_view`'s intrinsics as one program for JAX arrays (eagerly, one compilation per operation)."""
    return fx / stride, fy / stride, (cx - ox) / stride, (cy - oy) / stride


def view_frame_planes(planes, Rv: np.ndarray, cv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normals (B, 3), offsets (B,)) in float64 of a batch of planes (`Plane` with a leading batch axis, view
    or world frame) as view-frame planes n . X_view = d of the view with rotation `Rv` and centre `cv`."""
    offsets = np.asarray(planes.offset, np.float64).reshape(-1)
    normals = np.broadcast_to(np.asarray(planes.normal, np.float64), offsets.shape + (3,))
    if planes.frame == "world":  # n . X_world = d with X_world = R_v X_view + c_v
        normals, offsets = normals @ Rv, offsets - normals @ cv
    return normals, offsets


def _centre_points(cameras, view, us: np.ndarray, aux: dict, *, kind: str) -> np.ndarray:
    """(P (len(us), M, 2)): where the view's central pixel, on each plane at inverse distance `us`, lands in each
    of the M batched `cameras`' images (their pixels), on the host in float64."""
    from .._integrate.api import _host_camera, _host_cameras

    K, R, t = _host_cameras(cameras)
    Kv, Rv, cv = _host_camera(view)
    normals, offsets = view_frame_planes(_batch_planes(us, aux, kind=kind), Rv, cv)
    centre = np.array([(view.intrinsics.width - 1) / 2.0, (view.intrinsics.height - 1) / 2.0, 1.0])
    out = []
    for n, d in zip(normals, offsets):
        q = _kernels.plane_maps_np(K, R, t, Kv, Rv, cv, n, d)[:, :3] @ centre  # (M, 3)
        out.append(q[:, :2] / q[:, 2:3])
    return np.stack(out)


def aliases(cameras, view, u: np.ndarray, votes: np.ndarray, idx: list[int], aux: dict, *, kind: str) -> set[int]:
    """The layers (indices into `u`) that are aliases of a stronger one: at least `ALIAS_RATIO` x weaker, and
    every view's image point moves between the two planes by a multiple of half a pixel, to `ALIAS_TOL_PX`.

    Why: with regularly spaced cameras (a line, a grid) there are planes where the views' samples of the
    strong layer's surface all fall on the pixel grid or half-way between pixels; bilinear taps then smooth
    every sample alike and the spread dips a little, for every pixel at once. Averaged over pixels
    (`aggregate_spreads`) such a dip is a layer at a half, one and a half or twice the true disparity (a test
    scene: the target at 8.1 px with a vote of 0.90, an alias at 4.1 px with 0.028). A real surface behind an
    occluder can be as weak (0.03 x the strongest layer on the tuning scenes), so weakness alone does not
    say which is which; the geometry does."""
    if len(idx) < 2:
        return set()
    pts = _centre_points(cameras, view, u[np.asarray(idx)], aux, kind=kind)  # (L, M, 2)
    out = set()
    for a, i in enumerate(idx):
        for b, j in enumerate(idx):
            if votes[j] < ALIAS_RATIO * votes[i]:
                continue
            shift = 2.0 * (pts[a] - pts[b])  # in half pixels
            off = np.abs(shift - np.round(shift)) / 2.0
            if np.all(np.isfinite(off)) and np.all(off <= ALIAS_TOL_PX):
                out.add(i)
                break
    return out


def find_layers(votes: np.ndarray, min_significance: float = MIN_SIGNIFICANCE, margin: int = 1
                ) -> tuple[np.ndarray, list[int]]:
    """(significance (K,), indices of the layers nearest first): local maxima of the vote curve at least
    `margin` planes from either end (where a dip has planes on both sides) and at least `min_significance`
    robust standard deviations above its median (and above `MIN_VOTE_RATIO` x the median)."""
    v = np.asarray(votes, np.float64)
    med = float(np.median(v))
    mad = 1.4826 * float(np.median(np.abs(v - med))) + 1e-12
    sig = (v - med) / mad
    lo = max(1, int(margin))
    idx = [i for i in range(lo, len(v) - lo)
           if v[i] >= v[i - 1] and v[i] >= v[i + 1] and sig[i] >= min_significance and v[i] > MIN_VOTE_RATIO * med]
    # a plateau counts once
    out = [i for j, i in enumerate(idx) if j == 0 or i != idx[j - 1] + 1 or v[i] != v[idx[j - 1]]]
    return sig, out


def layer_sweep(images, alpha, cameras, view, view_index, u: np.ndarray, aux: dict, *, kind: str, du_px: float,
                full_du_px: float, batch: int = 16, progress: bool = False) -> LayerSweep:
    """The vote curve and layers of the planes at inverse distances `u` (near to far, `STEP_PX` apart).

    `du_px` is the inverse distance of one pixel of disparity at this resolution and `full_du_px` at the full
    resolution (for the layers' `disparity_px`).
    """
    src, a, cams, h, w = _sweep_inputs(images, alpha, cameras, view_index)
    n = len(u)
    spreads = sweep_spreads(src, a, cams, view, u, aux, kind=kind, width=w, height=h, batch=batch,
                            progress=progress)
    # The XLA path pads the last batch (one compiled shape); the CPU kernel computes only the planes asked for.
    evaluations = n if spread_method() == "cpu" else math.ceil(n / batch) * batch
    step = abs(float(u[1] - u[0])) / du_px if n > 1 else STEP_PX
    k = max(1, int(round(DIP_PX / step)))
    votes = dip_votes(aggregate_spreads(spreads, out=spreads), k)
    sig, idx = find_layers(votes, margin=k)
    alias = aliases(cams, view, u, votes, idx, aux, kind=kind)
    idx = [i for i in idx if i not in alias]
    weak = marginal(votes, sig, idx, MARGINAL_SIGNIFICANCE, MARGINAL_RATIO)
    idx = [i for i in idx if i not in weak]
    depth = 1.0 / np.asarray(u, np.float64)  # both plane families: u is the inverse depth at the ROI centre
    layers = tuple(Layer(index=int(i), distance=float(depth[i]), disparity_px=float(u[i] / full_du_px),
                         vote=float(votes[i]), significance=float(sig[i])) for i in idx)
    return LayerSweep(u=u, votes=votes, significance=sig, layers=layers, evaluations=evaluations)


def surfaces(layers: tuple[Layer, ...], idx: list[int], gap_px: float = SURFACE_PX) -> list[list[int]]:
    """The layers `idx` (indices into `layers`) grouped into surfaces, nearest first: sorted by disparity,
    a layer joins the surface of the next nearer one when their disparities differ by at most `gap_px`
    (full-resolution pixels).

    Why: one surface dips over a range of planes (the texture's own scale, the blur and the downsampling
    widen the dip), and noise or the surface's texture can split that range into several local maxima of the
    vote; the farthest of them then lies behind the target (on the 100 tuning scenes at 256 x 256 evaluation
    pixels, 10 of the 14 scenes whose target was found as a layer but not chosen had it so, 0.5-2 px off).
    The gap, `SURFACE_PX` = 1 px (half the dip test's reach, `DIP_PX`), is a compromise: 2 px took the 100
    tuning scenes' layer chosen before the polish from 72 to 75 within the depth of field and 1 px to 73, but
    on peeropt's own 50 small scenes (96 x 64, targets 2.6-8 px of disparity, foliage 1-1.5 px in front of
    them) 2 px merged the foliage with the target and took the foliage in 2 scenes (46 of 50 within the depth
    of field), 1 px in none (48)."""
    order = sorted(idx, key=lambda i: -layers[i].disparity_px)
    groups: list[list[int]] = []
    for i in order:
        if groups and layers[groups[-1][-1]].disparity_px - layers[i].disparity_px <= gap_px:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def choose_layer(layers: tuple[Layer, ...], rule: str = "farthest") -> tuple[int, str]:
    """(index into `layers` of the target, the reason). The layers are first grouped into surfaces
    (`surfaces`: layers within `SURFACE_PX` of disparity of each other); a surface is represented by its most
    significant layer. "farthest" (default): the farthest surface, the nearer ones taken for occluders in front
    of it; "nearest": the nearest surface; "best": the most significant layer.

    Layers with less than `INFINITY_PX` of disparity across the aperture are chosen only when there is no
    other: with (nearly) parallel cameras, content fixed in the image (a burnt-in stamp, a watermark, dead
    pixels) agrees best there, and a real surface that far is in focus on every plane beyond one pixel.
    """
    if not layers:
        raise ValueError("no layers")
    finite = [i for i, lay in enumerate(layers) if lay.disparity_px >= INFINITY_PX] or list(range(len(layers)))
    groups = surfaces(layers, finite, SURFACE_PX)

    def strongest(group):
        return max(group, key=lambda i: layers[i].significance)

    if rule == "nearest":
        group, word = groups[0], "nearest"
    elif rule == "best":
        group, word = [max(finite, key=lambda i: layers[i].significance)], "most significant"
    else:
        group, word = groups[-1], "farthest"
    pick = strongest(group)
    t = layers[pick]
    n_surf = len(groups)
    same = "" if len(group) < 2 else (
        f"; with {len(group) - 1} other layer(s) within {SURFACE_PX:g} px of disparity (one surface, its most "
        "significant layer taken)")
    nearer = [lay for i, lay in enumerate(layers) if i in finite and i not in group and lay.distance < t.distance]
    occl = "" if not nearer else (
        f"; the {len(nearer)} nearer layer(s) at " + ", ".join(f"{lay.distance:.3f} m" for lay in nearer)
        + " are taken for occluders in front of it")
    far = [lay for i, lay in enumerate(layers) if i not in finite]
    inf = "" if not far else (
        f"; {len(far)} layer(s) with less than {INFINITY_PX:g} px of disparity (at infinity: image-fixed content "
        "such as a stamp, or a surface beyond the depth of field) were not taken")
    return pick, (f"the {word} of {n_surf} surface(s) of {len(finite)} consistency layer(s): {t.distance:.3f} m "
                  f"({t.disparity_px:.2f} px of disparity, {t.significance:.1f} robust sd above the median vote)"
                  + same + occl + inf)


def with_roles(layers: tuple[Layer, ...], chosen: int) -> tuple[Layer, ...]:
    """The layers with their roles: "target" for the chosen one, "surface" for the others of its surface
    (`surfaces`), "occluder" nearer, "infinity" for those with less than `INFINITY_PX` of disparity (unless
    chosen), "beyond" the other farther ones."""
    d = layers[chosen].distance
    finite = [i for i, lay in enumerate(layers) if lay.disparity_px >= INFINITY_PX or i == chosen]
    same = next(g for g in surfaces(layers, finite, SURFACE_PX) if chosen in g)

    def role(i, lay):
        if i == chosen:
            return "target"
        if i in same:
            return "surface"
        if lay.disparity_px < INFINITY_PX:
            return "infinity"
        return "occluder" if lay.distance < d else "beyond"

    return tuple(dataclasses.replace(lay, role=role(i, lay)) for i, lay in enumerate(layers))


def polish_layer(images, alpha, cameras, view, view_index, u0: float, aux: dict, *, kind: str, full_du_px: float,
                 half_px: float) -> tuple[float, float, int]:
    """(u, vote, planes): the layer at `u0` located at full resolution: the vote curve of planes `POLISH_STEP_PX`
    full-resolution pixels apart within `half_px` pixels of disparity of `u0` (extended by `DIP_PX` on both
    sides), its highest interior point refined by a parabola through it and its neighbours. `u0` is kept
    when the curve has no interior maximum."""
    step = POLISH_STEP_PX * full_du_px
    k = max(1, int(round(DIP_PX / POLISH_STEP_PX)))
    m = int(math.ceil(half_px / POLISH_STEP_PX)) + k
    u = u0 + step * np.arange(m, -m - 1, -1)  # near to far
    u = u[u > 0.5 * step]
    src, a, cams, h, w = _sweep_inputs(images, alpha, cameras, view_index, view, (u[0], u[-1]), aux, kind)
    spreads = sweep_spreads(src, a, cams, view, u, aux, kind=kind, width=w, height=h, batch=len(u))
    votes = dip_votes(aggregate_spreads(spreads, out=spreads), k)
    inner = np.arange(k, len(u) - k)
    if len(inner) < 3:
        return float(u0), float("nan"), len(u)
    i = int(inner[np.argmax(votes[inner])])
    if not (votes[i] >= votes[i - 1] and votes[i] >= votes[i + 1]):
        return float(u0), float(votes[i]), len(u)
    y0, y1, y2 = votes[i - 1], votes[i], votes[i + 1]
    den = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / den if den < 0 else 0.0
    return float(u[i] + shift * (u[i + 1] - u[i])), float(y1), len(u)
