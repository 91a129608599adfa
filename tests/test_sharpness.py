"""Properties of the focus measures: sharpness ordering, invariances, masking, ROI, coverage model, autodiff."""

from __future__ import annotations

import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from peeropt._autofocus.measures import (
    MEASURES,
    _masked_median,
    estimate_view_noise,
    focus_map,
    focus_measure,
    valid_mask,
)

NAMES = sorted(MEASURES)
H, W = 64, 96  # H != W so that a swapped axis shows
VIEW_NOISE = 0.2  # per-view noise std of the synthetic integrals, in units of their mean brightness

# One home for tolerances.
TOL = {
    "f32_rel": 1e-5,  # same float32 computation reordered (eager vs jit vs vmap)
    "f32_abs": 1e-6,  # ... and absolute: a corrected score is a difference of two terms of order 0.1 - 1
    "scale_rel": 1e-4,  # brightness gain: only float32 rounding of g = I / mean differs
    "area_rel": 0.05,  # valid region of another size: erosion cuts the periodic texture at another phase
    "ref_rel": 1e-4,  # against scipy / OpenCV filters in float32
    "fd_rel": 1e-6,  # float64 central differences, step 1e-6
    "noise_floor": 0.12,  # a pure-noise integral scores within this fraction of its plain score from 0
    "sigma_rel": 0.05,  # robust noise estimate on 6000 Haar blocks
}


@pytest.fixture(autouse=True)
def _strict_rank_promotion():
    with jax.numpy_rank_promotion("raise"):
        yield


def _dead_leaves(h: int, w: int, seed: int, n: int = 300, radius=(2.0, 12.0)) -> np.ndarray:
    """Piecewise-constant occluding discs: sharp edges, little fine diagonal energy (like natural images)."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 0.5)
    yy, xx = np.mgrid[:h, :w]
    for _ in range(n):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(*radius)
        img[(yy - cy) ** 2 + (xx - cx) ** 2 < r**2] = rng.uniform(0.1, 1.0)
    return img


@functools.cache
def _texture() -> np.ndarray:
    return _dead_leaves(H, W, seed=0)


def _border_weight(border: int, views: float = 10.0) -> np.ndarray:
    weight = np.zeros((H, W))
    weight[border : H - border, border : W - border] = views
    return weight


@functools.cache
def _jitted(name: str, **kwargs):
    return jax.jit(functools.partial(focus_measure, measure=name, **kwargs))


@functools.cache
def _vmapped(name: str, **kwargs):
    return jax.jit(jax.vmap(functools.partial(focus_measure, measure=name, **kwargs)))


def _rel(a, b) -> float:
    return float(abs(a - b) / max(abs(b), 1e-12))


# --- sharpness ordering ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_blur_lowers_score_monotonically(name):
    sigmas = [0.0, 0.8, 1.6, 3.0]  # batches of 4 everywhere: one compilation per measure and option set
    stack = np.stack([ndimage.gaussian_filter(_texture(), s) if s else _texture() for s in sigmas])
    weights = np.broadcast_to(_border_weight(3), stack.shape)
    scores = np.asarray(_vmapped(name)(jnp.asarray(stack, jnp.float32), jnp.asarray(weights, jnp.float32)))
    assert np.all(np.diff(scores) < 0), scores


# --- normalisation ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_brightness_gain_leaves_score_unchanged(name):
    image = jnp.asarray(_texture(), jnp.float32)
    weight = jnp.asarray(_border_weight(3), jnp.float32)
    f = _jitted(name)
    assert _rel(f(3.7 * image, weight), f(image, weight)) < TOL["scale_rel"]


def test_channels_are_averaged():
    rng = np.random.default_rng(3)
    rgb = jnp.asarray(rng.uniform(0.2, 1.0, (H, W, 3)), jnp.float32)
    weight = jnp.asarray(_border_weight(2), jnp.float32)
    grey = jnp.mean(rgb, axis=-1)
    f = _jitted("teng")
    assert _rel(f(rgb, weight), f(grey, weight)) < TOL["f32_rel"]


@pytest.mark.parametrize("name", NAMES)
def test_valid_region_size_does_not_matter(name):
    # A periodic texture has the same statistics on any region; only the uncovered border grows.
    tile = _dead_leaves(8, 8, seed=5, n=12, radius=(1.0, 3.0))
    image = jnp.asarray(np.tile(tile, (H // 8, W // 8)), jnp.float32)
    large, small = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    large[8:56, 8:88] = 12.0  # 6 x 10 periods
    small[16:48, 24:72] = 12.0  # 4 x 6 periods
    f = _jitted(name)
    a, b = f(image, jnp.asarray(large)), f(image, jnp.asarray(small))
    assert _rel(b, a) < TOL["area_rel"], (float(a), float(b))


@pytest.mark.parametrize("name", NAMES)
def test_uncovered_pixels_cannot_affect_score(name):
    rng = np.random.default_rng(7)
    weight = rng.integers(0, 8, (H, W)).astype(np.float32)
    weight[20:50, 30:80] = 6.0  # a well-covered block so that the eroded set is not empty
    image = _texture().astype(np.float32)
    other = image.copy()
    low = weight < 3.0
    other[low] = rng.uniform(-1e3, 1e3, low.sum())
    other[low & (rng.uniform(size=(H, W)) < 0.1)] = np.nan
    f = _jitted(name, min_weight=3.0)
    a, b = f(jnp.asarray(image), jnp.asarray(weight)), f(jnp.asarray(other), jnp.asarray(weight))
    assert float(a) == float(b)
    assert np.isfinite(float(a))
    if name == "teng":  # the same threshold as a fraction of the views: 0.3 * 10 = 3
        c = _jitted(name, min_coverage=0.3, num_views=10)(jnp.asarray(other), jnp.asarray(weight))
        assert float(c) == float(a)


def test_no_valid_pixel_scores_zero():
    image = jnp.asarray(_texture(), jnp.float32)
    assert float(focus_measure(image, jnp.zeros((H, W)), measure="teng")) == 0.0
    assert float(jnp.sum(valid_mask(jnp.zeros((H, W))))) == 0.0


def test_valid_mask_is_eroded_by_support():
    weight = _border_weight(5)
    assert float(jnp.sum(valid_mask(weight, measure="glvn"))) == (H - 10) * (W - 10)
    assert float(jnp.sum(valid_mask(weight, measure="teng"))) == (H - 12) * (W - 12)
    # ROI rows 0..29, columns 0..19; rows/columns 0..4 uncovered; one more pixel off each side.
    assert float(jnp.sum(valid_mask(weight, measure="teng", roi=(0, 0, 20, 30)))) == (29 - 6) * (19 - 6)


# --- region of interest ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["teng", "lapv", "glvn"])
def test_roi_equals_crop_and_ignores_outside(name):
    image = _texture().astype(np.float32)
    weight = np.full((H, W), 5.0, np.float32)
    x, y, w, h = 10, 4, 50, 30  # x = column, y = row
    f = jax.jit(functools.partial(focus_measure, measure=name, roi=(x, y, w, h)))
    inside = f(jnp.asarray(image), jnp.asarray(weight))
    crop = focus_measure(image[y : y + h, x : x + w], weight[y : y + h, x : x + w], measure=name)
    assert _rel(inside, crop) < TOL["f32_rel"]
    changed = image.copy()
    changed[:, x + w :] = 0.0
    changed[y + h :, :] = 7.0
    assert float(f(jnp.asarray(changed), jnp.asarray(weight))) == float(inside)
    # Swapping x and y gives another region (and this one does not fit the height).
    with pytest.raises(ValueError, match="outside"):
        focus_measure(image, weight, measure=name, roi=(y, x, h, w + 40))


@pytest.mark.parametrize(
    "roi",
    [(-1, 0, 10, 10), (0, -2, 10, 10), (90, 0, 10, 10), (0, 60, 10, 10), (0, 0, 97, 10), (96, 0, 1, 1)],
)
def test_roi_outside_image_raises(roi):
    with pytest.raises(ValueError, match="outside"):
        focus_measure(jnp.ones((H, W)), jnp.ones((H, W)), roi=roi)


@pytest.mark.parametrize("roi", [(0, 0, 0, 10), (5, 5, 10, -1)])
def test_empty_roi_raises(roi):
    with pytest.raises(ValueError, match="empty"):
        focus_measure(jnp.ones((H, W)), jnp.ones((H, W)), roi=roi)


@pytest.mark.usefixtures("unchecked_annotations")  # deliberately mistyped arguments
def test_bad_arguments_raise():
    ones = jnp.ones((H, W))
    with pytest.raises(ValueError, match="four integers"):
        focus_measure(ones, ones, roi=(1.5, 0, 4, 4))
    with pytest.raises(ValueError, match="four integers"):
        focus_measure(ones, ones, roi=(1, 2, 3))
    with pytest.raises(ValueError, match="unknown focus measure"):
        focus_measure(ones, ones, measure="sharpest")
    with pytest.raises(ValueError, match="num_views"):
        focus_measure(ones, ones, min_coverage=0.5)
    with pytest.raises(ValueError, match=r"weight must be \(H, W\)"):
        focus_measure(ones, ones.T)
    with pytest.raises(ValueError, match="odd"):
        focus_map(ones, ones, window=4)


# --- coverage (noise-floor) correction -------------------------------------------------------------------------


@functools.cache
def _coverage_case():
    """A smooth target seen sharp by many views and out of focus by few, each view with independent noise."""
    rng = np.random.default_rng(11)
    target = 1.0 + 2.0 * ndimage.gaussian_filter(rng.normal(size=(H, W)), 2.0)
    few, many = 2.0, 30.0
    blurred = ndimage.gaussian_filter(target, 3.0)
    cases = [(blurred, few), (target, many), (blurred, many), (target, few)]
    images = [img + rng.normal(size=(H, W)) * VIEW_NOISE / np.sqrt(w) for img, w in cases]
    weights = [np.full((H, W), w) for _, w in cases]
    return jnp.asarray(np.stack(images), jnp.float32), jnp.asarray(np.stack(weights), jnp.float32)


@pytest.mark.parametrize("name", NAMES)
def test_few_noisy_views_do_not_beat_many_sharp_ones(name):
    images, weights = _coverage_case()
    for f in (_vmapped(name), _vmapped(name, view_noise=VIEW_NOISE)):  # estimated, then known noise
        blurred_few, sharp_many, blurred_many, sharp_few = np.asarray(f(images, weights))
        assert sharp_many > blurred_few, (blurred_few, sharp_many)
        assert sharp_many > blurred_many and sharp_few > blurred_few


def test_plain_measures_fail_the_coverage_case():
    # Without the correction the noisy low-coverage integral wins: the case is a real test.
    images, weights = _coverage_case()
    for name in ("lapv", "lapm", "lapd", "wavs"):
        blurred_few, sharp_many, _, _ = np.asarray(_vmapped(name, noise_correction=False)(images, weights))
        assert blurred_few > sharp_many, name


@functools.cache
def _noise_only(seed: int = 13):
    rng = np.random.default_rng(seed)
    weight = ndimage.zoom(rng.integers(1, 20, (8, 12)).astype(float), 8, order=0)  # blocks of coverage
    images = 2.0 * (1.0 + rng.normal(size=(4, H, W)) * VIEW_NOISE / np.sqrt(weight))
    return jnp.asarray(images, jnp.float32), jnp.asarray(np.broadcast_to(weight, images.shape), jnp.float32)


@pytest.mark.parametrize("name", NAMES)
def test_featureless_integral_scores_at_noise_floor(name):
    # The noise model: a constant scene with per-view noise std `view_noise` corrects to about 0.
    images, weights = _noise_only()
    corrected = np.mean(_vmapped(name, view_noise=VIEW_NOISE)(images, weights))
    plain = np.mean(_vmapped(name, noise_correction=False)(images, weights))
    assert abs(corrected) < TOL["noise_floor"] * plain, (corrected, plain)


@pytest.mark.parametrize("n", [1, 2, 7, 20001])  # the last one takes the bisection path
def test_masked_median(n):
    rng = np.random.default_rng(n)
    z = np.abs(rng.normal(size=n)).astype(np.float32)
    ok = rng.uniform(size=n) < 0.7
    ok[0] = True
    kept = np.sort(z[ok])
    assert float(jax.jit(_masked_median)(jnp.asarray(z), jnp.asarray(ok))) == kept[(len(kept) - 1) // 2]
    assert float(_masked_median(jnp.asarray(z), jnp.zeros(n, bool))) == 0.0


def test_view_noise_estimate():
    images, weights = _noise_only()
    est = jax.vmap(estimate_view_noise)(images, weights)
    np.testing.assert_allclose(est, VIEW_NOISE, rtol=TOL["sigma_rel"])
    # Piecewise-constant content is not mistaken for noise.
    assert float(estimate_view_noise(_texture(), _border_weight(0))) < 1e-3


# --- transformations: eager, jit, vmap, grad -------------------------------------------------------------------


@functools.cache
def _batch():
    rng = np.random.default_rng(17)
    images = np.stack([ndimage.gaussian_filter(_dead_leaves(H, W, seed=s), 0.7 * s) for s in range(4)])
    images += 0.02 * rng.normal(size=images.shape)  # no exactly flat patches: |x| has a kink at 0
    weights = rng.integers(0, 12, (4, H, W)).astype(np.float32)
    weights[:, 10:55, 10:85] = np.maximum(weights[:, 10:55, 10:85], 4.0)
    return jnp.asarray(images, jnp.float32), jnp.asarray(weights)


@pytest.mark.parametrize("name", NAMES)
def test_eager_jit_vmap_agree(name):
    images, weights = _batch()
    eager = np.array([focus_measure(i, w, measure=name) for i, w in zip(images, weights)])
    jitted = np.array([_jitted(name)(i, w) for i, w in zip(images, weights)])
    vmapped = np.asarray(_vmapped(name)(images, weights))
    np.testing.assert_allclose(jitted, eager, rtol=TOL["f32_rel"], atol=TOL["f32_abs"])
    np.testing.assert_allclose(vmapped, eager, rtol=TOL["f32_rel"], atol=TOL["f32_abs"])


@pytest.mark.parametrize("name", NAMES)
def test_gradients_are_finite_and_match_finite_differences(name):
    images, weights = _batch()
    grad32 = jax.jit(jax.grad(functools.partial(focus_measure, measure=name)))
    assert np.all(np.isfinite(grad32(images[1], weights[1])))
    # x64 only inside this context; arrays made here are float64 and jit caches are keyed by dtype.
    with jax.enable_x64(True):
        rng = np.random.default_rng(19)
        image = jnp.asarray(np.asarray(images[1], np.float64)[12:44, 8:56])  # 32 x 48 keeps it cheap
        weight = jnp.asarray(np.asarray(weights[1], np.float64)[12:44, 8:56])
        direction = jnp.asarray(rng.normal(size=image.shape))
        f = jax.jit(jax.value_and_grad(functools.partial(focus_measure, measure=name)))
        value, grad = f(image, weight)
        assert value.dtype == jnp.float64
        eps = 1e-6
        fd = (f(image + eps * direction, weight)[0] - f(image - eps * direction, weight)[0]) / (2 * eps)
        assert _rel(jnp.vdot(grad, direction), fd) < TOL["fd_rel"], (float(jnp.vdot(grad, direction)), float(fd))
    assert jnp.ones(1).dtype == jnp.float32


# --- against independent filters -------------------------------------------------------------------------------


@functools.cache
def _random_image():
    return np.random.default_rng(23).uniform(0.1, 1.0, (H, W)).astype(np.float32)


def _plain(name, image):
    return float(focus_measure(image, jnp.ones((H, W)), measure=name, noise_correction=False))


def test_lapv_matches_scipy_laplace():
    image = _random_image()
    g = image.astype(np.float64) / image.mean()
    ref = np.var(ndimage.laplace(g)[1:-1, 1:-1])
    assert _rel(_plain("lapv", image), ref) < TOL["ref_rel"]


def test_teng_matches_opencv_sobel():
    image = _random_image()
    g = image.astype(np.float64) / image.mean()
    gx, gy = cv2.Sobel(g, cv2.CV_64F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_64F, 0, 1, ksize=3)
    ref = np.mean((gx**2 + gy**2)[1:-1, 1:-1])
    assert _rel(_plain("teng", image), ref) < TOL["ref_rel"]
    ref_tenv = np.var((gx**2 + gy**2)[1:-1, 1:-1])
    assert _rel(_plain("tenv", image), ref_tenv) < TOL["ref_rel"]


def test_lapm_and_grae_match_numpy_differences():
    image = _random_image()
    g = image.astype(np.float64) / image.mean()
    lx = np.abs(ndimage.correlate1d(g, [1, -2, 1], axis=1))
    ly = np.abs(ndimage.correlate1d(g, [1, -2, 1], axis=0))
    assert _rel(_plain("lapm", image), np.mean((lx + ly)[1:-1, 1:-1])) < TOL["ref_rel"]
    dx, dy = np.diff(g, axis=1)[1:-1, 1:], np.diff(g, axis=0)[1:, 1:-1]
    assert _rel(_plain("grae", image), np.mean(dx**2 + dy**2)) < TOL["ref_rel"]
    assert _rel(_plain("glvn", image), np.var(image) / np.mean(image) ** 2) < TOL["ref_rel"]


# --- focus map -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["teng", "lapv", "tenv"])
def test_focus_map_whole_window_equals_global_score(name):
    image = jnp.asarray(_texture(), jnp.float32)
    weight = jnp.asarray(_border_weight(3), jnp.float32)
    big = 2 * max(H, W) + 1
    fmap = focus_map(image, weight, measure=name, window=big)
    assert fmap.shape == (H, W)
    assert _rel(fmap[H // 2, W // 2], focus_measure(image, weight, measure=name)) < 1e-3


def test_focus_map_finds_the_sharp_half_and_transforms():
    image = _texture().copy()
    image[:, W // 2 :] = ndimage.gaussian_filter(image, 2.0)[:, W // 2 :]
    weight = _border_weight(2)
    f = jax.jit(functools.partial(focus_map, measure="teng", window=9))
    fmap = np.asarray(f(jnp.asarray(image, jnp.float32), jnp.asarray(weight, jnp.float32)))
    assert np.all(fmap[weight == 0] == 0)
    left, right = fmap[8:-8, 8 : W // 2 - 8], fmap[8:-8, W // 2 + 8 : -8]
    assert np.median(left) > 3 * np.median(right)
    eager = focus_map(image, weight, measure="teng", window=9)
    # Running box sums in float32 reorder additions: atol 1e-5 on values of order 0.05.
    np.testing.assert_allclose(eager, fmap, rtol=1e-5, atol=1e-5)
    images, weights = _batch()
    stack = jax.jit(jax.vmap(functools.partial(focus_map, measure="teng", window=9)))(images, weights)
    single = focus_map(images[2], weights[2], measure="teng", window=9)
    np.testing.assert_allclose(stack[2], single, rtol=1e-5, atol=1e-5)
