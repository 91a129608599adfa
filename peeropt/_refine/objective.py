"""The data of one level (downsampled, blurred grey images seen through the fixed view) and the per-view samples
and residuals the solvers minimise.

Geometry: the view is the recorded camera of image `view` at its original pose (it does not move while poses
are corrected); the focal surface is intersected with the view's pixel rays once per level, giving view-frame
points X. Image i sees X at `x_i = E_i^T (A_i X + b_i - t_i)` with `A_i = R_i^T R_v` and
`b_i = R_i^T (c_v - c_i)` computed on the host in float64 (relative to the view, so float32 keeps its precision
far from the world origin), `(t_i, E_i = exp([r_i]))` its correction (see `corrections`), and the pixel
`K_i x_i`. Sampling is the integrator's own bilinear sampler (`_integrate.xla.sample_image`), so a correction
that aligns the samples aligns the integral.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .._geometry.cameras import Intrinsics, matmul
from .._geometry.surfaces import Surface
from .._integrate import xla
from .._io.grey import channel_mean
from .._io.recordings import Recording
from .._threads import each_index
from .corrections import rodrigues, to_corrections
from .options import RESIDUALS

__all__ = ["Level", "Fit", "grey_transform", "grey_images", "matched_exposure", "hard_masks", "make_level",
           "view_points", "sample_views", "template", "robust", "residuals", "consistency", "level_factors"]


class Level(NamedTuple):
    """One level's arrays (device, float32).

    Attributes:
        images: (N, h * w, 1) grey images above their dark level divided by their mean (`grey_transform`),
            box-averaged by `factor` and blurred.
        alpha: (N, h * w) masks or None.
        A, b: (N, 3, 3), (N, 3) the images' rotations and centres relative to the view (see the module).
        K: (N, 4) fx, fy, cx, cy of each image at this level (pixels).
        view: (4,) the view's fx, fy, cx, cy at this level; width, height: the level's image size (static).
    """

    images: jax.Array
    alpha: jax.Array | None
    A: jax.Array
    b: jax.Array
    K: jax.Array
    view: jax.Array
    width: int
    height: int


def _box_one(a: np.ndarray, f: int) -> np.ndarray:
    """Box average of one float32 (H, W) by an integer factor, the last H % f rows and W % f columns dropped
    (OpenCV's area resampling, whose integer factors average whole f x f blocks)."""
    h2, w2 = a.shape[0] // f, a.shape[1] // f
    if f == 1:
        return a
    return cv2.resize(np.ascontiguousarray(a[: h2 * f, : w2 * f]), (w2, h2), interpolation=cv2.INTER_AREA)


def _channel_mean(image) -> np.ndarray:
    """(H, W) float32 mean over the channels of one stored (H, W, C) image."""
    return channel_mean(image)


def _apply_transform(values: np.ndarray, scale, shift) -> np.ndarray:
    """`scale * values + shift` (`grey_transform`; broadcast) as `scale * (values - zero)` with `zero = -shift / scale`
    in float64: a thermal camera's counts (28000 + 300) keep their contrast's precision in float32, as when the
    dark level was subtracted first."""
    scale = np.asarray(scale, np.float64)
    zero = (-np.asarray(shift, np.float64) / scale).astype(np.float32)
    return (values - zero) * scale.astype(np.float32)


BLUR_RADIUS = 8  # `_blur_kernel`'s taps on each side of the centre


def _blur_kernel(sigma: float) -> np.ndarray:
    """(2 * BLUR_RADIUS + 1,) float32 normalised Gaussian taps of standard deviation `sigma` pixels, truncated at
    `BLUR_RADIUS` pixels (so at 3 sigma for sigma up to 8/3)."""
    x = np.arange(-BLUR_RADIUS, BLUR_RADIUS + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / max(float(sigma), 1e-3)) ** 2)
    return (k / k.sum()).astype(np.float32)


def _blur_one(a: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Separable blur of one float32 (H, W) by `kernel` (`_blur_kernel`), borders by edge replication.

    On the host with OpenCV, inside `make_level`'s thread pool: the images are host arrays here anyway, and the
    same filter as a jitted sum of shifted slices took 66 s to compile on an H200 for every level's shape."""
    return cv2.sepFilter2D(a, cv2.CV_32F, kernel, kernel, borderType=cv2.BORDER_REPLICATE)


BLACK_PERCENTILE = 1.0  # the recording's dark level: this percentile of its (kept) grey values
BLACK_SAMPLES = 1 << 20  # ... estimated from at most this many evenly strided pixels


GAIN_RANGE = (0.5, 2.0)  # `matched_exposure` clamps each image's gain to this range
EXPOSURE_SAMPLES = 1 << 16  # ... and reads at most this many evenly strided pixels of each image


def matched_exposure(grey: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(N, H, W) float32: each image's values mapped by `a_i g + b_i` so that its median and its spread (the median
    absolute deviation) over its kept pixels (weight > 0.5; all without weights) become the medians of those over
    the recording; the gain `a_i` is clamped to `GAIN_RANGE` and is 1 where an image's spread is 0.

    Why: the consistency compares values across images, so a per-frame exposure change (auto exposure) or offset
    (a thermal camera's offset drifts between flat-field corrections) reads as disagreement everywhere, which no
    pose can remove and which drowns the texture's: on the independent evaluation's thermal scenes (per-frame
    offsets of about 1.2 K beside a target contrast of about 0.2 K) the refinement did not move from the true
    poses' error (1.99 -> 2.05 cm) or ran to its bounds. Parallax changes an image's content only a little, so
    its median and spread are properties of its exposure."""
    g = np.asarray(grey, np.float32)
    n = g.shape[0]
    flat = g.reshape(n, -1)
    step = max(1, flat.shape[1] // EXPOSURE_SAMPLES)
    kept = None if weights is None else np.asarray(weights, np.float32).reshape(n, -1)[:, ::step] > 0.5
    gain, offset = _exposure_fit(flat[:, ::step], kept)
    return g * gain[:, None, None].astype(np.float32) + offset[:, None, None].astype(np.float32)


def _exposure_fit(sample: np.ndarray, kept: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(gain (N,), offset (N,)) of `matched_exposure` from each image's strided sample (N, S) and where it is kept
    (N, S) bool or None (an image with fewer than 16 kept samples uses all of them)."""
    n = sample.shape[0]
    med, mad = np.empty(n), np.empty(n)

    def one(i):
        x = sample[i] if kept is None or kept[i].sum() < 16 else sample[i][kept[i]]
        med[i] = np.median(x)
        mad[i] = np.median(np.abs(x - med[i]))

    each_index(one, n)  # on every core: 300 images of 1080 x 1080 took 0.76 s on one
    ref_med, ref_mad = float(np.median(med)), float(np.median(mad))
    gain = np.where(mad > 0, ref_mad / np.where(mad > 0, mad, 1.0), 1.0)
    gain = np.clip(gain, *GAIN_RANGE)
    return gain, ref_med - gain * med


def grey_transform(recording: Recording, exposure: str = "match") -> tuple[np.ndarray, np.ndarray]:
    """(scale (N,), shift (N,)) float64 such that image i's grey values are `scale[i] * m_i + shift[i]`, `m_i` its
    channel mean (float32): above the recording's dark level (the `BLACK_PERCENTILE` of its kept grey values) and
    divided by the (masked) mean of what is left; with `exposure="match"` each image first brought to the
    recording's typical median and spread (`matched_exposure`).

    Why the dark level: the residuals, the robust scale and the prior are in units of this brightness, so what
    it measures must be contrast. A photo's dark level is near 0 and changes little; a thermal camera's counts
    sit on a large offset (the scene's ambient temperature: the independent evaluation's thermal scenes have a
    mean of 28700 counts and a standard deviation of 170), which divided by the mean alone made every
    difference about 0.6 % of the unit and the prior held the corrections at 0 (1.99 -> 2.05 cm with the true
    masks on such a scene).

    Why a transform and not the images: every statistic comes from strided samples and per-image sums of the
    stored pixels, and the levels apply the transform after box-averaging and blurring (both commute with it),
    so no float32 copy of the whole recording is made (300 RGB images of 1080 x 1080: 1.4 GB, and about 20 s of
    host work with the copies the levels made of it)."""
    images = np.asarray(recording.images)
    n, h, w, c = images.shape
    hw = h * w
    flat = images.reshape(n, hw, c)
    weights = None if recording.masks is None else np.asarray(recording.masks, np.float32).reshape(n, hw)
    gain, offset = np.ones(n), np.zeros(n)
    if exposure == "match":
        step = max(1, hw // EXPOSURE_SAMPLES)
        sample = channel_mean(flat[:, ::step])
        gain, offset = _exposure_fit(sample, None if weights is None else weights[:, ::step] > 0.5)
    # The dark level, from evenly strided pixels of the whole recording (each through its image's exposure).
    at = np.arange(0, n * hw, max(1, n * hw // BLACK_SAMPLES))
    img = at // hw
    g32, o32 = gain.astype(np.float32), offset.astype(np.float32)
    sample = channel_mean(images.reshape(n * hw, c)[at]) * g32[img] + o32[img]
    if weights is not None:
        kept = weights.reshape(-1)[at] > 0.5
        sample = sample[kept] if kept.any() else sample
    black = float(np.float32(np.percentile(sample, BLACK_PERCENTILE)))
    # The mean above the dark level, from each image's (weighted) sum of channel means.
    if weights is not None and float(weights.sum()) > 0:
        sums = np.array([float(np.dot(weights[i], _channel_mean(images[i]).reshape(-1).astype(np.float64)))
                         for i in range(n)])
        count = weights.sum(axis=1, dtype=np.float64)
    else:
        sums = np.empty(n)

        def one(i):
            sums[i] = flat[i].sum(dtype=np.float64) / c

        each_index(one, n)
        count = np.full(n, float(hw))
    mean = float(np.sum(gain * sums + (offset - black) * count) / np.sum(count))
    d = mean if mean > 0 else 1.0
    return gain / d, (offset - black) / d


def grey_images(recording: Recording, exposure: str = "match") -> np.ndarray:
    """(N, H, W) float32 grey images of `grey_transform` (the levels never make this array; for inspection and
    tests)."""
    scale, shift = grey_transform(recording, exposure)
    out = np.empty(np.shape(recording.images)[:3], np.float32)
    for i in range(len(out)):
        out[i] = _apply_transform(_channel_mean(recording.images[i]), scale[i], shift[i])
    return out


def hard_masks(masks: np.ndarray | None, threshold: float) -> np.ndarray | None:
    """(N, H, W) float32 0 / 1: the pixels whose mask is at least `threshold` (the masks as given when it is 0;
    None without masks). An image none of whose pixels reaches the threshold keeps its soft mask (a mask of
    uniform partial weights is a weighting, not an occluder outline)."""
    if masks is None or threshold <= 0:
        return masks
    m = np.asarray(masks, np.float32)
    hard = (m >= np.float32(threshold)).astype(np.float32)
    empty = ~hard.reshape(len(m), -1).any(axis=1)
    hard[empty] = m[empty]
    return hard


def make_level(recording: Recording, transform: tuple[np.ndarray, np.ndarray], masks: np.ndarray | None, view: int,
               factor: int, blur_px: float) -> Level:
    """The arrays of one level of downsampling `factor` (see `Level`): each image's channel mean box-averaged,
    blurred and mapped by `transform` (`grey_transform`'s scale and shift), with `masks` (N, H, W) or None
    (`refine_poses` passes the recording's masks made hard once, `hard_masks`: a pixel whose mask lies between 0
    and 1 mixes the occluder's value into the target's, which a soft weight only scales down).

    With masks, images are filtered as normalised convolutions, `filter(g a) / filter(a)`, so an occluder's
    (alpha 0) values never leak into the kept pixels beside it; the level's alpha is `filter(a)`. Box and blur
    are linear and keep constants, so the transform's shift (the dark level) is subtracted before them, in
    float32 as `_apply_transform` does, and its scale applied after them."""
    stored = recording.images
    n = len(recording)
    h, w = recording.height // factor, recording.width // factor
    images = np.empty((n, h, w), np.float32)
    al = None if masks is None else np.empty((n, h, w), np.float32)
    scale64, shift64 = (np.broadcast_to(np.asarray(x, np.float64), (n,)) for x in transform)
    scale, zero = scale64.astype(np.float32), (-shift64 / scale64).astype(np.float32)
    kernel = _blur_kernel(blur_px) if blur_px > 0 else None
    filt = (lambda a: a) if kernel is None else (lambda a: _blur_one(a, kernel))  # noqa: E731

    def one(i):
        g = _channel_mean(stored[i]) - zero[i]
        if masks is None:
            images[i] = filt(_box_one(g, factor)) * scale[i]
        else:
            m = np.asarray(masks[i], np.float32)
            images[i], al[i] = filt(_box_one(g * m, factor)), filt(_box_one(m, factor))

    each_index(one, n)  # numpy's conversions and OpenCV's resampling release the GIL
    alpha = None
    if al is not None:
        seen = al > 1e-3
        images = np.where(seen, images / np.maximum(al, 1e-3) * scale[:, None, None], 0.0).astype(np.float32)
        alpha = np.where(seen, np.clip(al, 0.0, 1.0), 0.0)
    R, c = recording.rotation, recording.translation
    Rt = np.swapaxes(R, -1, -2)
    A = Rt @ R[view]
    b = np.einsum("nij,nj->ni", Rt, c[view][None, :] - c)
    s = 1.0 / factor
    K = np.stack([recording.fx * s, recording.fy * s, (recording.cx + 0.5) * s - 0.5,
                  (recording.cy + 0.5) * s - 0.5], axis=1)
    return Level(jnp.asarray(images.reshape(n, h * w, 1), jnp.float32),
                 None if alpha is None else jnp.asarray(alpha.reshape(n, h * w), jnp.float32),
                 jnp.asarray(A, jnp.float32), jnp.asarray(b, jnp.float32), jnp.asarray(K, jnp.float32),
                 jnp.asarray(K[view], jnp.float32), int(w), int(h))


def view_points(surface: Surface, level: Level, R_world_view, c_world_view, layers: bool = False):
    """View-frame points ((h, w) arrays X, Y, Z) where the view's rays meet `surface`, and the hit mask (h, w);
    with `layers`, `surface` is a stack of K surfaces and each array gains a leading axis K.

    `R_world_view`, `c_world_view` place a world-frame surface; they are not used for a view-frame one.
    One jitted program per level shape (eagerly, each of its twenty operations compiled alone for every level)."""
    return _view_points(surface, level.view, R_world_view, c_world_view, level.width, level.height, layers)


@functools.partial(jax.jit, static_argnames=("width", "height", "layers"))
def _view_points(surface: Surface, view, R_world_view, c_world_view, width: int, height: int, layers: bool):
    if layers:
        return jax.vmap(lambda s: _view_points(s, view, R_world_view, c_world_view, width, height, False))(surface)
    fx, fy, cx, cy = (view[k] for k in range(4))
    rays = Intrinsics(fx, fy, cx, cy, width, height).rays(dtype=jnp.float32)
    if surface.frame == "view":
        t, hit = surface.intersect(jnp.zeros(3, jnp.float32), rays)
    else:
        R = jnp.asarray(R_world_view, jnp.float32)
        t, hit = surface.intersect(jnp.asarray(c_world_view, jnp.float32), matmul(rays, R.T))
    pts = rays * t[..., None]
    return (pts[..., 0], pts[..., 1], pts[..., 2]), hit


def _sample_one(z, bound, src, alpha, A, b, K, pts, hit, width: int, height: int):
    """Image i's value and weight (each (h, w), alpha-weighted) at the points, under the correction of z (6,)."""
    corr = to_corrections(z, bound)
    Et = rodrigues(corr[3:]).T
    M = jnp.concatenate([matmul(Et, A), matmul(Et, b - corr[:3])[:, None]], axis=1)  # (3, 4)
    zero, one = jnp.zeros((), K.dtype), jnp.ones((), K.dtype)
    Kmat = jnp.stack([jnp.stack([K[0], zero, K[2]]), jnp.stack([zero, K[1], K[3]]), jnp.stack([zero, zero, one])])
    values, weight, _ = xla.sample_image(src, 0, matmul(Kmat, M), pts, hit, width, height, alpha, jnp.float32,
                                         False)
    return values[0], weight


def sample_views(z, bound, level: Level, pts, hit):
    """Every image's (value, weight), each (N, h, w), under the corrections of z (N, 6)."""
    one = lambda z_i, src, a, A, b, K: _sample_one(z_i, bound, src, a, A, b, K, pts, hit, level.width,  # noqa: E731
                                                   level.height)
    if level.alpha is None:
        return jax.vmap(lambda z_i, src, A, b, K: one(z_i, src, None, A, b, K))(z, level.images, level.A, level.b,
                                                                               level.K)
    return jax.vmap(one)(z, level.images, level.alpha, level.A, level.b, level.K)


class Template(NamedTuple):
    """For each image, the mean of the other views (N, h, w) and where it counts (N, h, w)."""

    mean: jax.Array
    valid: jax.Array


def template(values, weights, min_other_weight, kind: str = "mean") -> Template:
    """For image i, the leave-one-out mean (sum of the others' values) / (sum of their weights) ("mean"), or the
    median of every view's sample with weight >= 0.5 ("median": robust to occluders seen in a minority of the
    views, i's own sample included); valid where the others' weight reaches `min_other_weight`."""
    S, W = jnp.sum(values, axis=0), jnp.sum(weights, axis=0)
    other_w = W[None] - weights
    valid = other_w >= min_other_weight - 1e-4
    if kind == "median":
        seen = weights >= 0.5
        samples = jnp.where(seen, values / jnp.where(seen, weights, 1.0), jnp.nan)
        med = jnp.nanmedian(samples, axis=0)
        mean = jnp.broadcast_to(jnp.where(jnp.isnan(med), 0.0, med)[None], values.shape)
    else:
        mean = (S[None] - values) / jnp.where(valid, other_w, 1.0)
    return Template(jnp.where(valid, mean, 0.0), valid.astype(values.dtype))


def robust(e, scale, loss: str = "charbonnier"):
    """The robust residual whose square is the loss: "charbonnier", e / (1 + (e / c)^2)^(1/4) (squared: e^2 for
    |e| << c, about c |e| beyond), or "geman-mcclure", e / (1 + (e / c)^2)^(1/2) (squared: bounded by c^2, so an
    outlier pulls no more than c however large). "auto" is resolved before (`refine.auto_loss`)."""
    if loss not in RESIDUALS:
        raise ValueError(f"robust: loss {loss!r} is not one of {', '.join(RESIDUALS)}")
    power = -0.5 if loss == "geman-mcclure" else -0.25
    return e * (1.0 + (e / scale) ** 2) ** power


class Fit(NamedTuple):
    """How samples are compared (static under jit): `min_other_weight`, the robust `scale` and `loss`, the
    `template` kind, and `offset`: whether each image's mean difference to its template is removed (see
    `RefinePosesOptions.exposure`)."""

    min_other_weight: float
    scale: float
    loss: str
    template: str
    offset: bool = False


def residuals(value, weight, mean, valid, fit: Fit):
    """Residuals (P,) of one image (P = its surface pixels, over every layer of a stack) against its template:
    weight * robust(sample - template) where the template is valid. With `fit.offset` the image's weighted mean
    difference over those pixels is subtracted first: its brightness offset, eliminated in closed form (the
    least-squares offset for the current pose), so that an offset left by the exposure matching (occluders in
    one image move its median) is not fitted by moving the camera."""
    ok = weight > 1e-6
    s = value / jnp.where(ok, weight, 1.0)
    d = s - mean
    if fit.offset:
        wv = jnp.where(ok, weight * valid, 0.0)
        d = d - jnp.sum(wv * d) / jnp.maximum(jnp.sum(wv), 1e-6)
    r = jnp.where(ok, weight * valid * robust(d, fit.scale, fit.loss), 0.0)
    return r.reshape(-1)


def consistency(z, bound, level: Level, pts, hit, fit: Fit):
    """The consistency objective: the sum of squared residuals of every image against its template, divided by
    the summed weight of the samples that count (a mean robust squared disagreement, in units of the squared
    mean brightness)."""
    v, w = sample_views(z, bound, level, pts, hit)
    t = template(v, w, fit.min_other_weight, fit.template)
    r = jax.vmap(residuals, in_axes=(0, 0, 0, 0, None))(v, w, t.mean, t.valid, fit)
    return jnp.sum(r * r) / jnp.maximum(jnp.sum(w * t.valid), 1e-6)


def level_factors(recording: Recording, levels) -> list[int]:
    """The levels' factors, each capped so that the level keeps at least 8 x 8 pixels."""
    cap = max(1, int(math.floor(min(recording.width, recording.height) / 8)))
    return [min(int(f), cap) for f in levels]
