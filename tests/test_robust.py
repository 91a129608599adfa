"""Robust integrals (`integrate(..., reduce="median" | "trimmed")`) against a numpy reference, and their point:
an occluder left in a minority of the views does not pull them."""

from __future__ import annotations

import numpy as np
import pytest

import peeropt as po
from peeropt._integrate.robust import reduce_sorted

W, H, N = 30, 20, 7  # W != H on purpose


@pytest.fixture(scope="module")
def scene():
    rec, _ = po.plane_recording(width=W, height=H, samples=N, aperture=0.3, distance=4.0, rotate_deg=2.0,
                                texture=po.random_texture(1, cell=0.05))
    return rec


def _per_view_samples(rec, surface):
    """(N, H, W, C) samples and (N, H, W) alpha of each image alone on `surface`, seen from the middle view."""
    view = rec.camera(N // 2)
    values, alphas = [], []
    for i in range(len(rec)):
        one = po.integrate(rec.subset([i]), surface, view, method="points")
        values.append(np.asarray(one.image))
        alphas.append(np.asarray(one.weight))
    return np.stack(values), np.stack(alphas)


def _reference(values, alphas, reduce, trim=0.2):
    """The numpy reduction: over the samples with alpha >= 1/2, median or trimmed mean (floor(trim k) dropped)."""
    out = np.zeros(values.shape[1:], np.float64)
    count = np.zeros(values.shape[1:3], np.float64)
    for r in range(values.shape[1]):
        for c in range(values.shape[2]):
            ok = alphas[:, r, c] >= 0.5
            k = int(ok.sum())
            count[r, c] = k
            if k == 0:
                continue
            s = np.sort(values[ok, r, c].astype(np.float64), axis=0)
            if reduce == "median":
                out[r, c] = np.median(s, axis=0)
            else:
                d = int(np.floor(trim * k))
                out[r, c] = s[d:k - d].mean(axis=0)
    return out, count


@pytest.mark.parametrize("reduce", ["median", "trimmed"])
def test_robust_integral_matches_numpy_reference(scene, reduce):
    plane = po.Plane.at_distance(4.3, tilt_x=0.05)  # slightly off focus: the samples differ between views
    values, alphas = _per_view_samples(scene, plane)
    want, count = _reference(values, alphas, reduce)
    got = po.integrate(scene, plane, N // 2, reduce=reduce)
    np.testing.assert_array_equal(np.asarray(got.weight), count)
    assert count.min() < N and count.max() == N  # some pixels are seen by fewer views: the count matters
    np.testing.assert_allclose(np.asarray(got.image), want, atol=1e-5)


def test_mean_equals_the_default_integral(scene):
    plane = po.Plane.at_distance(4.0)
    a, b = po.integrate(scene, plane), po.integrate(scene, plane, reduce="mean")
    np.testing.assert_array_equal(np.asarray(a.image), np.asarray(b.image))


def test_minority_occluder_pulls_the_mean_not_the_median():
    """A bright occluder in two of seven views: where all seven see the (smooth, focused) target, the mean moves
    by about 2/7 of the occluder's contrast, the median and the trimmed mean hardly at all."""
    scene, _ = po.plane_recording(width=W, height=H, samples=N, aperture=0.3, distance=4.0)
    plane = po.Plane.at_distance(4.0)
    full = po.integrate(scene, plane, N // 2)
    exact, seen_by_all = np.asarray(full.image), np.asarray(full.weight) == N
    assert seen_by_all.sum() > 100
    images = np.array(scene.images)
    images[:2, 5:15, 8:22] = 1.0
    dirty = po.Recording(images=images, rotation=scene.rotation, translation=scene.translation, fx=scene.fx,
                         fy=scene.fy, cx=scene.cx, cy=scene.cy, names=scene.names)
    hit = np.zeros((H, W), bool)
    for i in range(2):  # the view pixels where an occluded image pixel lands
        one = po.integrate(dirty.subset([i]), plane, scene.camera(N // 2), method="points")
        hit |= np.asarray(one.image)[..., 0] > 0.999
    region = seen_by_all & hit
    assert region.sum() > 50
    err = lambda x: float(np.abs(np.asarray(x.image) - exact)[region].mean())  # noqa: E731
    mean = err(po.integrate(dirty, plane, N // 2))
    median = err(po.integrate(dirty, plane, N // 2, reduce="median"))
    trimmed = err(po.integrate(dirty, plane, N // 2, reduce="trimmed", trim=0.3))
    assert mean > 0.05
    assert median < 0.1 * mean and trimmed < 0.1 * mean, (mean, median, trimmed)


def test_masks_leave_out_samples(scene):
    plane = po.Plane.at_distance(4.3)
    masks = np.ones((N, H, W), np.float32)
    masks[0] = 0.0  # image 0 masked out entirely but for one pixel (an empty mask is an error)
    masks[0, 0, 0] = 1.0
    got = po.integrate(scene.with_masks(masks), plane, N // 2, reduce="median")
    values, alphas = _per_view_samples(scene.with_masks(masks), plane)
    want, count = _reference(values, alphas, "median")
    np.testing.assert_array_equal(np.asarray(got.weight), count)
    np.testing.assert_allclose(np.asarray(got.image), want, atol=1e-5)


def test_reduce_sorted_edge_cases():
    v = np.array([[1.0, 5.0], [3.0, 7.0], [2.0, 9.0], [10.0, 0.0]], np.float32)
    ok = np.array([[True, False], [True, False], [True, False], [False, False]])
    med, k = reduce_sorted(v, ok, "median", 0.2)
    np.testing.assert_allclose(np.asarray(med), [2.0, 0.0])
    np.testing.assert_array_equal(np.asarray(k), [3, 0])
    both = np.ones_like(ok)
    med, _ = reduce_sorted(v, both, "median", 0.2)
    np.testing.assert_allclose(np.asarray(med), [2.5, 6.0])  # even count: the mean of the middle two
    tm, _ = reduce_sorted(v, both, "trimmed", 0.25)  # drop one at each end of four
    np.testing.assert_allclose(np.asarray(tm), [2.5, 6.0])


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"reduce": "max"}, "reduce must be one of mean, median, trimmed"),
    ({"reduce": "trimmed", "trim": 0.5}, r"trim must be in \[0, 0.5\)"),
    ({"reduce": "median", "method": "pallas"}, "points path"),
])
def test_bad_reduce_options_are_named(scene, kwargs, match):
    with pytest.raises(po.OptionError, match=match):
        po.integrate(scene, po.Plane.at_distance(4.0), **kwargs)


def test_cli_integrate_reduce(scene, tmp_path):
    from peeropt._cli.main import main
    from peeropt._io.recordings import save_recording

    save_recording(scene, tmp_path / "rec")
    assert main(["integrate", str(tmp_path / "rec"), "--distance", "4.3", "--reduce", "median",
                 "--out", str(tmp_path / "m.npy"), "--weight-out", str(tmp_path / "w.npy")]) == 0
    want = po.integrate(po.load_recording(tmp_path / "rec"), po.Plane.at_distance(4.3), reduce="median")
    np.testing.assert_allclose(np.load(tmp_path / "m.npy"), np.asarray(want.image), atol=1e-6)
    np.testing.assert_array_equal(np.load(tmp_path / "w.npy"), np.asarray(want.weight))
    assert main(["integrate", str(tmp_path / "rec"), "--distance", "4", "--reduce", "trimmed", "--trim", "0.7",
                 "--out", str(tmp_path / "t.npy")]) == 2
