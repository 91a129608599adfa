"""Focus measures (sharpness) of integral images, after Pertuz, Puig & Garcia (2013).

Every measure maps an integral `image (H, W, C)` and its coverage `weight (H, W)` (docs/conventions.md: the
number of views, or the alpha sum, that covered each pixel; 0 = uncovered) to one scalar that is larger when
the image is sharper. All functions are pure, jit-able, vmappable over leading batch axes (`jax.vmap`) and
differentiable with respect to the image. Options after `*` that change the program (`measure`, `roi`,
`window`, `noise_correction`) are static under `jax.jit`; `min_weight` and `view_noise` may be traced.
Filters are 3 x 3 stencils written as sums of shifted slices, which XLA fuses into one pass (about ten times
faster on CPU than `lax.conv_general_dilated` with one channel); box sums are separable window sums.

Pipeline (shared by `focus_measure` and `focus_map`):

1. Grey: a multi-channel image becomes one channel by the channel mean.
2. Region: an optional ROI `(x, y, w, h)` in pixels (x = column, y = row) crops the image. The valid set V
   holds the ROI pixels with `weight >= threshold`, `threshold = max(min_weight, min_coverage * num_views)`.
   Pixels outside V are set to 0 before filtering, so their values can never reach a score.
3. Scale: the grey image is divided by its mean over V, so `g = grey / mean_V(grey)` is dimensionless and a
   brightness gain cancels. GLVN thereby becomes the squared coefficient of variation; every derivative
   measure becomes a relative (contrast-like) energy. A mean of 0 is left unscaled (never a division by 0).
4. Support: V is eroded by the operator's support radius r (a (2r + 1)^2 min-filter, image border and ROI edge
   count as invalid) to E, so a filter never straddles an uncovered pixel or the ROI edge.
5. Average: each per-pixel term is averaged over E (variances are taken over E), never summed, so the area of
   the valid region does not matter. With no valid pixel the score is 0.
6. Coverage correction (`noise_correction=True`, the default), the noise-floor model: an integral pixel is the
   mean of `w` views, `I = s + n` with `s` the focused content and `n` the residue of per-view content that
   is not on the focal surface (sensor noise, out-of-focus occluder texture), modelled as independent across
   views and pixels with per-view standard deviation `view_noise` (in units of the mean brightness, so the
   same in `g`). Its variance in the integral is `view_noise^2 / w`, so a plain measure rises where few views
   overlap. For a linear filter k the response noise variance at p is `view_noise^2 * (k^2 * (1/w))(p)`
   (correlation of 1/w with the squared kernel). Each measure subtracts the expected value of its noise
   term: exact for the quadratic measures (GLVN, LAPV, TENG, GRAE, and TENV including its signal x noise
   cross term), and the pure-noise floor `sqrt(2/pi) * sigma` per absolute response for the L1 measures
   (LAPM, LAPD, WAVS). A corrected score can be slightly negative: below the expected noise floor.
   `view_noise=None` estimates it from the image being scored (`estimate_view_noise`: robust median of
   coverage-normalised Haar HH coefficients). That estimate counts fine diagonal texture of the focused
   content as noise; an autofocus should rather estimate it once per recording (e.g. from a raw view with
   weight 1, whose fine content is exactly the per-view residue the model describes) and pass it in.
   The model ignores the spatial correlation that bilinear resampling gives the noise.

Operators (correlation kernels; "mean" is over E):

- ``lapv``: variance of the Laplacian, `var(g * [[0,1,0],[1,-4,1],[0,1,0]])` (Pech-Pacheco 2000).
- ``lapm``: modified Laplacian, `mean(|g * [1,-2,1]| + |g * [1,-2,1]^T|)` (Nayar 1994).
- ``lapd``: diagonal Laplacian, LAPM plus the two diagonal second differences divided by sqrt(2)
  (Thelen 2009).
- ``teng``: Tenengrad, `mean(Gx^2 + Gy^2)` with 3 x 3 Sobel responses (Krotkov 1987). Alias ``tenengrad``.
- ``tenv``: Tenengrad variance, `var(Gx^2 + Gy^2)` (Pech-Pacheco 2000), as in Pertuz's reference code.
- ``glvn``: normalised grey-level variance, `var(grey) / mean(grey)^2` (Santos 1997 divide by the mean
  once; dividing by its square makes it scale invariant). Support radius 0.
- ``grae``: energy of gradient, `mean(dx^2 + dy^2)` with forward differences (Subbarao 1993).
- ``wavs``: sum of wavelet coefficients, `mean(|LH| + |HL| + |HH|)` of an undecimated one-level orthonormal
  Haar transform (Yang 2003 use a decimated transform; undecimated keeps the score shift invariant).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .roi import Roi, check_roi

__all__ = [
    "MEASURES",
    "focus_measure",
    "focus_map",
    "valid_mask",
    "estimate_view_noise",
]

# Median of |N(0, 1)|: turns a median absolute deviation into a standard deviation.
_MAD_TO_STD = 0.6744897501960817
_SQRT_2_OVER_PI = math.sqrt(2.0 / math.pi)
# Halvings of [-1, max z]: enough to separate neighbouring float32 order statistics.
_BISECTION_STEPS = 40
# Sorting wins below this many Haar blocks on CPU (and compiles faster); bisection above (65536 blocks at
# 512 x 512: 3 ms instead of 15 ms).
_SORT_BELOW = 16384

# --------------------------------------------------------------------------------------------------------------
# Kernels (correlation kernels, rows = y, columns = x)

_LAPLACE = np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], np.float64)
_LAP_X = np.array([[0, 0, 0], [1, -2, 1], [0, 0, 0]], np.float64)
_LAP_Y = _LAP_X.T
_LAP_D1 = np.array([[0, 0, 1], [0, -2, 0], [1, 0, 0]], np.float64) / math.sqrt(2.0)
_LAP_D2 = np.array([[1, 0, 0], [0, -2, 0], [0, 0, 1]], np.float64) / math.sqrt(2.0)
_SOBEL_X = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], np.float64)
_SOBEL_Y = _SOBEL_X.T
# Forward differences and the 2 x 2 Haar details, embedded in 3 x 3 with the anchor at the centre.
_DIFF_X = np.array([[0, 0, 0], [0, -1, 1], [0, 0, 0]], np.float64)
_DIFF_Y = _DIFF_X.T
_HAAR_LH = np.array([[0, 0, 0], [0, 1, 1], [0, -1, -1]], np.float64) / 2.0
_HAAR_HL = _HAAR_LH.T
_HAAR_HH = np.array([[0, 0, 0], [0, 1, -1], [0, -1, 1]], np.float64) / 2.0


def _correlate(x: Float[Array, "h w"], kernels: np.ndarray) -> list[Float[Array, "h w"]]:
    """Correlate one image with a stack of (k, 3, 3) kernels, zero padded, same size.

    Written as a sum of shifted slices: XLA fuses it into one pass, about 10 times faster on CPU than
    `lax.conv_general_dilated` with a single input channel.
    """
    height, width = x.shape
    padded = jnp.pad(x, 1)
    outs = []
    for kernel in kernels:
        acc = None
        for (i, j), c in np.ndenumerate(kernel):
            if c != 0:
                term = float(c) * padded[i : i + height, j : j + width]
                acc = term if acc is None else acc + term
        outs.append(acc)
    # A list, not a stack: summing the responses in Python keeps the whole measure one fused loop.
    return outs


class _Reducer(NamedTuple):
    """Averages over the eroded valid set: a scalar (whole image) or a map (local window)."""

    mean: Callable[[Array], Array]
    var: Callable[[Array], Array]


def _global_reducer(mask: Float[Array, "h w"]) -> _Reducer:
    count = jnp.sum(mask)
    denom = jnp.maximum(count, 1.0)

    def mean(x):
        return jnp.sum(x * mask) / denom

    def var(x):
        # Two-pass variance: float32 loses digits in E[x^2] - E[x]^2 when the mean is large.
        return mean(jnp.square(x - mean(x)))

    return _Reducer(mean, var)


def _box(x: Float[Array, "h w"], window: int) -> Float[Array, "h w"]:
    """Sum over a window x window box centred at each pixel (zero outside the image), separably.

    Two 1-D window sums rather than running-sum differences, which lose float32 digits in long rows.
    """
    half = window // 2
    x = jax.lax.reduce_window(x, 0.0, jax.lax.add, (window, 1), (1, 1), ((half, half), (0, 0)))
    return jax.lax.reduce_window(x, 0.0, jax.lax.add, (1, window), (1, 1), ((0, 0), (half, half)))


def _local_reducer(mask: Float[Array, "h w"], window: int) -> _Reducer:
    count = _box(mask, window)
    denom = jnp.maximum(count, 1.0)

    def mean(x):
        return _box(x * mask, window) / denom

    def var(x):
        return mean(jnp.square(x)) - jnp.square(mean(x))

    return _Reducer(mean, var)


# --------------------------------------------------------------------------------------------------------------
# Operators. Each takes the normalised grey image g (H, W), the noise model (or None when the correction is
# off) and a reducer; it returns a scalar or an (H, W) map.


class _Noise(NamedTuple):
    """Integral noise of the coverage model: variance `view_noise^2 / w` at each pixel of V."""

    view_noise: Float[Array, ""]  # per-view std, in units of the valid mean brightness
    inv_weight: Float[Array, "h w"]  # 1 / w on V, 0 elsewhere

    @property
    def var(self) -> Float[Array, "h w"]:
        return jnp.square(self.view_noise) * self.inv_weight

    def response_var(self, kernels: np.ndarray) -> list[Float[Array, "h w"]]:
        """Noise variance of each filter response: `view_noise^2 * (k^2 correlated with 1 / w)`."""
        return [jnp.square(self.view_noise) * v for v in _correlate(self.inv_weight, np.square(kernels))]

    def response_std(self, kernels: np.ndarray) -> list[Float[Array, "h w"]]:
        # The square root acts on weights only, never on a traced view_noise: no infinite slope at 0.
        gains = _correlate(self.inv_weight, np.square(kernels))
        return [self.view_noise * jnp.sqrt(jnp.maximum(v, 0.0)) for v in gains]


def _l1_measure(kernels: np.ndarray):
    def op(g, noise: _Noise | None, red: _Reducer):
        score = red.mean(sum(jnp.abs(r) for r in _correlate(g, kernels)))
        if noise is not None:
            # E|n| = sqrt(2 / pi) sigma for zero-mean Gaussian noise: the score of a featureless integral.
            score = score - _SQRT_2_OVER_PI * red.mean(sum(noise.response_std(kernels)))
        return score

    return op


def _energy_measure(kernels: np.ndarray):
    def op(g, noise: _Noise | None, red: _Reducer):
        score = red.mean(sum(jnp.square(r) for r in _correlate(g, kernels)))
        if noise is not None:
            score = score - red.mean(sum(noise.response_var(kernels)))
        return score

    return op


def _lapv(g, noise: _Noise | None, red: _Reducer):
    lap = _correlate(g, _LAPLACE[None])[0]
    score = red.var(lap)
    if noise is not None:
        score = score - red.mean(noise.response_var(_LAPLACE[None])[0])
    return score


def _tenv(g, noise: _Noise | None, red: _Reducer):
    gx2, gy2 = (jnp.square(r) for r in _correlate(g, np.stack([_SOBEL_X, _SOBEL_Y])))
    if noise is None:
        return red.var(gx2 + gy2)
    nx, ny = noise.response_var(np.stack([_SOBEL_X, _SOBEL_Y]))
    # With G = (a + n)^2 per axis, n ~ N(0, v): E[G] = a^2 + v and Var[G] = 4 v a^2 + 2 v^2. Remove the bias
    # pixel by pixel, then the noise variance, estimating a^2 by G - v (Sobel x and y responses to white
    # noise are uncorrelated, so the axes add).
    g_unbiased = gx2 + gy2 - nx - ny
    excess = 4.0 * (nx * gx2 + ny * gy2) - 2.0 * (jnp.square(nx) + jnp.square(ny))
    return red.var(g_unbiased) - red.mean(excess)


def _glvn(g, noise: _Noise | None, red: _Reducer):
    score = red.var(g)
    if noise is not None:
        score = score - red.mean(noise.var)
    return score


class _Operator(NamedTuple):
    fn: Callable
    radius: int  # support radius: the valid set is eroded by a (2 r + 1)^2 window


_OPERATORS: dict[str, _Operator] = {
    "lapv": _Operator(_lapv, 1),
    "lapm": _Operator(_l1_measure(np.stack([_LAP_X, _LAP_Y])), 1),
    "lapd": _Operator(_l1_measure(np.stack([_LAP_X, _LAP_Y, _LAP_D1, _LAP_D2])), 1),
    "teng": _Operator(_energy_measure(np.stack([_SOBEL_X, _SOBEL_Y])), 1),
    "tenv": _Operator(_tenv, 1),
    "glvn": _Operator(_glvn, 0),
    "grae": _Operator(_energy_measure(np.stack([_DIFF_X, _DIFF_Y])), 1),
    "wavs": _Operator(_l1_measure(np.stack([_HAAR_LH, _HAAR_HL, _HAAR_HH])), 1),
}
_ALIASES = {"tenengrad": "teng"}


def _operator(measure: str) -> _Operator:
    name = _ALIASES.get(measure, measure)
    if name not in _OPERATORS:
        known = ", ".join(sorted([*_OPERATORS, *_ALIASES]))
        raise ValueError(f"unknown focus measure {measure!r}; known: {known}")
    return _OPERATORS[name]


# --------------------------------------------------------------------------------------------------------------
# Shared preprocessing


def _threshold(min_weight, min_coverage, num_views):
    if min_coverage is None:
        return min_weight
    if num_views is None:
        raise ValueError("min_coverage is a fraction of the number of views: pass num_views as well")
    return jnp.maximum(min_weight, min_coverage * num_views)


def _grey(image) -> Float[Array, "h w"]:
    image = jnp.asarray(image)
    if not jnp.issubdtype(image.dtype, jnp.floating):
        image = image.astype(jnp.float32)
    if image.ndim == 3:
        return jnp.mean(image, axis=-1)
    if image.ndim == 2:
        return image
    raise ValueError(f"image must be (H, W, C) or (H, W), got shape {image.shape}")


def _erode(mask: Float[Array, "h w"], radius: int) -> Float[Array, "h w"]:
    """Min-filter over a (2 r + 1)^2 window (separable); outside the image counts as invalid."""
    height, width = mask.shape
    size = 2 * radius + 1
    padded = jnp.pad(mask, radius)
    rows = functools.reduce(jnp.minimum, [padded[i : i + height] for i in range(size)])
    return functools.reduce(jnp.minimum, [rows[:, j : j + width] for j in range(size)])


class _Prepared(NamedTuple):
    g: Float[Array, "h w"]  # grey / mean over V, 0 outside V
    valid: Float[Array, "h w"]  # V as 0/1
    inv_weight: Float[Array, "h w"]  # 1 / weight on V, 0 outside


def _prepare(image, weight, roi, threshold) -> _Prepared:
    grey = _grey(image)
    weight = jnp.asarray(weight, dtype=grey.dtype)
    if weight.shape != grey.shape:
        raise ValueError(f"weight must be (H, W) = {grey.shape}, got shape {weight.shape}")
    if roi is not None:
        x, y, w, h = check_roi(roi, width=grey.shape[1], height=grey.shape[0])
        grey = grey[y : y + h, x : x + w]
        weight = weight[y : y + h, x : x + w]
    # weight > 0 as well, so that 1 / weight exists even when min_weight <= 0.
    valid_b = (weight >= threshold) & (weight > 0)
    valid = valid_b.astype(grey.dtype)
    # Uncovered pixels may hold anything (even NaN): zero them before any product with the mask.
    grey = jnp.where(valid_b, grey, 0.0)
    mean = jnp.sum(grey) / jnp.maximum(jnp.sum(valid), 1.0)
    scale = jnp.abs(mean)
    scale = jnp.where(scale > 0, scale, 1.0)
    inv_weight = jnp.where(valid_b, 1.0 / jnp.where(valid_b, weight, 1.0), 0.0)
    return _Prepared(grey / scale, valid, inv_weight)


def _haar_hh_sigma(p: _Prepared) -> Float[Array, ""]:
    """Robust per-view noise std from decimated Haar HH blocks, each scaled by its coverage."""
    hgt, wid = (p.g.shape[0] // 2) * 2, (p.g.shape[1] // 2) * 2

    def blocks(x):
        return x[:hgt, :wid].reshape(hgt // 2, 2, wid // 2, 2)

    g, inv_w, valid = blocks(p.g), blocks(p.inv_weight), blocks(p.valid)
    hh = 0.5 * (g[:, 0, :, 0] - g[:, 0, :, 1] - g[:, 1, :, 0] + g[:, 1, :, 1])
    # Orthonormal Haar: var(HH) = sum over the block of (1/4) view_noise^2 / w.
    gain = 0.25 * jnp.sum(inv_w, axis=(1, 3))
    ok = jnp.min(valid, axis=(1, 3)) > 0
    # Double where: keeps the gradient of the dropped blocks finite (gain is 0 there).
    z = jnp.abs(hh) / jnp.sqrt(jnp.where(ok, gain, 1.0))
    return _masked_median(z.ravel(), ok.ravel()) / _MAD_TO_STD


def _masked_median(z: Float[Array, " n"], ok: Bool[Array, " n"]) -> Float[Array, ""]:
    """Lower median of the non-negative z[ok] (0 when none), differentiable like a sort.

    Large inputs: bisection on the count below a threshold (cheaper than sorting on CPU), then the largest
    selected value under the final bound, so the gradient reaches that one element as it does through a sort.
    """
    rank = (jnp.sum(ok) - 1) // 2  # 0-based rank of the lower median
    if z.size <= _SORT_BELOW:
        ordered = jnp.sort(jnp.where(ok, z, jnp.inf))
        return jnp.where(rank >= 0, ordered[jnp.maximum(rank, 0)], 0.0)
    zs = jax.lax.stop_gradient(jnp.where(ok, z, 0.0))

    def step(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        enough = jnp.sum(ok & (zs <= mid)) > rank
        return jnp.where(enough, lo, mid), jnp.where(enough, mid, hi)

    start = (jnp.asarray(-1.0, z.dtype), jnp.max(zs))
    _, hi = jax.lax.fori_loop(0, _BISECTION_STEPS, step, start)
    median = jnp.max(jnp.where(ok & (zs <= hi), z, -1.0))
    return jnp.where(rank >= 0, median, 0.0)


def _noise(p: _Prepared, noise_correction: bool, view_noise) -> _Noise | None:
    if not noise_correction:
        return None
    sigma = _haar_hh_sigma(p) if view_noise is None else jnp.asarray(view_noise, p.g.dtype)
    return _Noise(sigma, p.inv_weight)


# --------------------------------------------------------------------------------------------------------------
# Public API


def valid_mask(
    weight: Float[ArrayLike, "h w"],
    *,
    measure: str = "tenengrad",
    min_weight: float | Float[ArrayLike, ""] = 1.0,
    min_coverage: float | None = None,
    num_views: int | None = None,
    roi: Roi | None = None,
) -> Float[Array, "hr wr"]:
    """The pixels a measure averages over: covered enough, inside the ROI, eroded by the operator's support.

    Args:
        weight: (H, W) coverage from the integrator.
        measure, min_weight, min_coverage, num_views, roi: as in `focus_measure`.

    Returns:
        (h, w) float mask of 0/1 over the ROI (the whole image without one). Its sum is the pixel count.
    """
    op = _operator(measure)
    weight = jnp.asarray(weight)
    p = _prepare(
        jnp.zeros(weight.shape, jnp.result_type(weight, jnp.float32)),
        weight,
        roi,
        _threshold(min_weight, min_coverage, num_views),
    )
    return _erode(p.valid, op.radius)


def estimate_view_noise(
    image: Float[ArrayLike, "h w c"] | Float[ArrayLike, "h w"],
    weight: Float[ArrayLike, "h w"],
    *,
    min_weight: float | Float[ArrayLike, ""] = 1.0,
    roi: Roi | None = None,
) -> Float[Array, ""]:
    """Per-view noise standard deviation, as a fraction of the mean brightness, from one integral image.

    Donoho's median absolute deviation of the finest diagonal (HH) Haar coefficients, each divided by the
    noise gain `sqrt(mean(1 / w))` of its 2 x 2 block, so integrals of different coverage give the same
    per-view value. Sparse edges barely move the median; dense fine texture is counted as noise.

    Args:
        image: (H, W, C) or (H, W) image; weight: (H, W) coverage; min_weight, roi: as in `focus_measure`.

    Returns:
        Scalar `view_noise` to pass to `focus_measure` / `focus_map`.
    """
    return _haar_hh_sigma(_prepare(image, weight, roi, min_weight))


def focus_measure(
    image: Float[ArrayLike, "h w c"] | Float[ArrayLike, "h w"],
    weight: Float[ArrayLike, "h w"],
    *,
    measure: str = "tenengrad",
    min_weight: float | Float[ArrayLike, ""] = 1.0,
    min_coverage: float | None = None,
    num_views: int | None = None,
    roi: Roi | None = None,
    noise_correction: bool = True,
    view_noise: float | Float[ArrayLike, ""] | None = None,
) -> Float[Array, ""]:
    """Sharpness of an integral image over its well-covered pixels (higher = sharper).

    See the module docstring for the operators and each normalisation step.

    Args:
        image: (H, W, C) or (H, W) integral image; channels are averaged.
        weight: (H, W) coverage (views or alpha sum per pixel); 0 = uncovered.
        measure: one of `MEASURES` (or the alias "tenengrad"); static.
        min_weight: absolute coverage a pixel needs to count (may be traced).
        min_coverage: optional fraction of `num_views`; the threshold is `max(min_weight, min_coverage *
            num_views)`.
        num_views: number of views of the recording, needed with `min_coverage`.
        roi: optional `(x, y, w, h)` in pixels, x = column, y = row; static. AutofocusError (a ValueError)
            when empty or not inside the image (`peeropt._autofocus.roi.check_roi`).
        noise_correction: subtract the expected noise floor of the coverage model (default on); static.
        view_noise: per-view noise standard deviation as a fraction of the mean brightness; None estimates it
            from this image (`estimate_view_noise`).

    Returns:
        Scalar score in the image's float dtype; 0 when no pixel is valid.
    """
    op = _operator(measure)
    p = _prepare(image, weight, roi, _threshold(min_weight, min_coverage, num_views))
    noise = _noise(p, noise_correction, view_noise)
    return op.fn(p.g, noise, _global_reducer(_erode(p.valid, op.radius)))


def focus_map(
    image: Float[ArrayLike, "h w c"] | Float[ArrayLike, "h w"],
    weight: Float[ArrayLike, "h w"],
    *,
    measure: str = "tenengrad",
    window: int = 15,
    min_weight: float | Float[ArrayLike, ""] = 1.0,
    min_coverage: float | None = None,
    num_views: int | None = None,
    noise_correction: bool = True,
    view_noise: float | Float[ArrayLike, ""] | None = None,
) -> Float[Array, "h w"]:
    """Local sharpness: the measure averaged over a `window x window` box around each pixel.

    The same terms as `focus_measure`, with the average over the eroded valid set taken in a box instead of
    the whole image (variances are local variances); scaling uses the global valid mean, so maps of one focal
    stack are comparable pixel by pixel. Vmap it over the stack and take the argmax for depth from focus.

    Args:
        image, weight, measure, min_weight, min_coverage, num_views, noise_correction, view_noise: as in
            `focus_measure`.
        window: odd box size in pixels; static.

    Returns:
        (H, W) map; 0 where the pixel is invalid or its box holds no valid pixel.
    """
    if int(window) != window or window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd integer, got {window!r}")
    op = _operator(measure)
    p = _prepare(image, weight, None, _threshold(min_weight, min_coverage, num_views))
    noise = _noise(p, noise_correction, view_noise)
    mask = _erode(p.valid, op.radius)
    local = op.fn(p.g, noise, _local_reducer(mask, int(window)))
    return jnp.where((p.valid > 0) & (_box(mask, int(window)) > 0), local, 0.0)


def _bind(name: str) -> Callable[..., Float[Array, ""]]:
    fn = functools.partial(focus_measure, measure=name)
    functools.update_wrapper(fn, focus_measure)
    return fn


# name -> `focus_measure` with that operator: `MEASURES["lapv"](image, weight, roi=...)`.
MEASURES: dict[str, Callable[..., Float[Array, ""]]] = {name: _bind(name) for name in _OPERATORS}
