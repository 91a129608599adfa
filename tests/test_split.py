"""The split-aperture agreement of the layers search: the halves, the windowed correlation of fine detail, the
votes, the downsampled recording, and a dense scene whose target only this detector finds."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import peeropt as po
from peeropt._autofocus import search
from peeropt._autofocus.layers import Layer
from peeropt._autofocus.split import (
    CONFIRM_PLANES,
    CONFIRM_SIGNIFICANCE,
    DETAIL_SIGMA,
    WINDOW_PX,
    agreement,
    agreement_votes,
    confirmed,
    downsampled,
    outer_thirds,
    owned_votes,
    peak_offset,
    pixel_votes,
    split_views,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_eval.generator import make_scene  # noqa: E402


def _line_recording(offsets: np.ndarray, width: int = 40, height: int = 24) -> po.Recording:
    n = len(offsets)
    rng = np.random.default_rng(0)
    return po.Recording(images=rng.integers(0, 255, (n, height, width, 1), dtype=np.uint8),
                        rotation=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), translation=offsets,
                        fx=np.full(n, 30.0), fy=np.full(n, 30.0), cx=np.full(n, (width - 1) / 2),
                        cy=np.full(n, (height - 1) / 2))


@pytest.mark.parametrize("axis", [0, 1])
def test_split_views_halves_along_the_apertures_longer_axis(axis):
    rng = np.random.default_rng(3)
    n = 9
    t = np.zeros((n, 3))
    t[:, axis] = rng.permutation(np.linspace(-0.2, 0.2, n))  # index order is not position order
    t[:, 1 - axis] = rng.normal(0, 0.01, n)  # a little spread across the line
    rec = _line_recording(t)
    first, second = split_views(rec, rec.camera(4))
    assert len(first) == len(second) == 4 and not set(first) & set(second)
    along = t[:, axis]
    lo, hi = along[first], along[second]
    assert (lo.max() < hi.min()) or (hi.max() < lo.min())  # one half on each side
    middle = set(range(n)) - set(first) - set(second)
    assert len(middle) == 1 and along[middle.pop()] == pytest.approx(np.median(along))


@pytest.mark.parametrize("n", [9, 11, 31])
def test_outer_thirds_are_the_ends_of_the_aperture(n):
    rng = np.random.default_rng(n)
    t = np.zeros((n, 3))
    t[:, 1] = rng.permutation(np.linspace(-0.15, 0.15, n))  # a vertical line, shuffled
    rec = _line_recording(t)
    first, last = outer_thirds(rec, rec.camera(n // 2))
    m = n // 3
    assert len(first) == len(last) == m and list(first) == sorted(first) and list(last) == sorted(last)
    along = t[:, 1]
    order = np.sort(along)
    lo, hi = sorted([along[first], along[last]], key=lambda a: a.mean())
    np.testing.assert_array_equal(np.sort(lo), order[:m])
    np.testing.assert_array_equal(np.sort(hi), order[n - m:])
    halves = split_views(rec, rec.camera(n // 2))
    # each third lies inside one half: the thirds' baseline is longer than the halves'
    assert set(first) <= set(halves[0]) or set(first) <= set(halves[1])
    assert set(last) <= set(halves[0]) or set(last) <= set(halves[1])


def test_confirmed_keeps_the_layers_the_other_baseline_also_finds():
    x = np.arange(80, dtype=np.float64)
    rng = np.random.default_rng(5)
    noise = rng.normal(0.0, 1e-3, 80) + 0.01

    def bump(i, h):
        return h * np.exp(-0.5 * ((x - i) / 0.7) ** 2)

    other = noise + bump(31, 0.05) + bump(60 + CONFIRM_PLANES + 1, 0.05)  # a layer near 30, none near 60
    assert confirmed([30, 60], other, 2) == [30]
    assert confirmed([31 + CONFIRM_PLANES + 1], other, 2) == []  # one plane too far
    # a bump below CONFIRM_SIGNIFICANCE confirms nothing
    from peeropt._autofocus.layers import find_layers

    weak = noise + bump(30, 1e-3)
    sig, _ = find_layers(weak, min_significance=0.0, margin=2)
    assert sig[30] < CONFIRM_SIGNIFICANCE
    assert confirmed([30], weak, 2) == []


def _ncc_reference(a, b, ok):
    """The windowed correlation of the fine detail, pixel by pixel in float64."""
    da = np.where(ok, a - cv2.GaussianBlur(a, (0, 0), DETAIL_SIGMA), 0.0).astype(np.float64)
    db = np.where(ok, b - cv2.GaussianBlur(b, (0, 0), DETAIL_SIGMA), 0.0).astype(np.float64)
    h, w = a.shape
    r = WINDOW_PX // 2
    pa = cv2.copyMakeBorder(da, r, r, r, r, cv2.BORDER_REFLECT_101)
    pb = cv2.copyMakeBorder(db, r, r, r, r, cv2.BORDER_REFLECT_101)
    out = np.full((h, w), np.nan)
    for y in range(h):
        for x in range(w):
            wa, wb = pa[y:y + WINDOW_PX, x:x + WINDOW_PX], pb[y:y + WINDOW_PX, x:x + WINDOW_PX]
            den = np.sqrt((wa * wa).sum() * (wb * wb).sum())
            if ok[y, x] and den > 0:
                out[y, x] = (wa * wb).sum() / den
    return out


def test_agreement_is_the_windowed_correlation_of_fine_detail():
    rng = np.random.default_rng(1)
    a = rng.normal(0, 1, (2, 23, 31)).astype(np.float32)
    b = a.copy()
    b[1] = np.roll(a[1], 3, axis=1) + rng.normal(0, 0.3, a[1].shape).astype(np.float32)
    wa = np.ones_like(a)
    wb = np.ones_like(a)
    wa[:, :, :4] = 0.2  # poorly covered columns are left out
    got = agreement(a, b, wa, wb)
    assert np.all(np.isnan(got[:, :, :4]))
    for j in range(2):
        ok = (wa[j] >= 0.5) & (wb[j] >= 0.5)
        np.testing.assert_allclose(got[j][ok], _ncc_reference(a[j], b[j], ok)[ok], atol=2e-4)
    assert np.nanmin(got[0]) > 0.999  # the same detail agrees everywhere
    assert np.nanmedian(got[1]) < 0.3  # shifted by 3 px it does not


def test_agreement_votes_match_their_definition():
    rng = np.random.default_rng(2)
    t = rng.uniform(0, 1, (30, 5, 4)).astype(np.float32)
    t[0, 0, 0] = np.nan
    k = 3
    got = agreement_votes(t, k)
    flat = t.reshape(30, -1).astype(np.float64)
    want = np.zeros(30)
    for i in range(1, 29):
        for p in range(flat.shape[1]):
            v = flat[i, p]
            if not (v >= flat[i - 1, p] and v >= flat[i + 1, p]):
                continue
            nb = [flat[j, p] for j in (i - k, i + k) if 0 <= j < 30 and np.isfinite(flat[j, p])]
            if nb and v > max(nb):
                want[i] += v - max(nb)
    np.testing.assert_allclose(got, want / flat.shape[1], atol=1e-6)


def test_owned_votes_count_each_pixel_at_its_best_plane():
    v = np.zeros((6, 4), np.float32)
    v[1, 0], v[4, 0] = 0.5, 0.1  # pixel 0: best at plane 1
    v[4, 1] = 0.3  # pixel 1: plane 4 only; pixel 2 votes nowhere
    v[2, 3], v[4, 3] = 0.2, 0.2  # pixel 3: a tie goes to the nearer plane
    np.testing.assert_allclose(owned_votes(v), np.array([0, 0.5, 0.2, 0, 0.3, 0]) / 4, atol=1e-7)


def test_owned_votes_drop_far_bumps_of_pixels_on_a_nearer_surface():
    rng = np.random.default_rng(6)
    K, P = 60, 400
    v = np.zeros((K, P), np.float32)
    v[20] = rng.uniform(0.2, 0.3, P)  # every pixel sees an opaque surface at plane 20 ...
    v[45, :200] = rng.uniform(0.02, 0.03, 200)  # ... and half of them make a small bump behind it
    v += rng.uniform(0, 1e-3, (K, P)).astype(np.float32) * (rng.uniform(0, 1, (K, P)) < 0.05)
    from peeropt._autofocus.layers import find_layers

    _, plain = find_layers(v.mean(axis=1), margin=2)
    assert 45 in plain  # the mean vote has the bump as a layer
    assert confirmed([20, 45], owned_votes(v), 2) == [20]  # owned votes have none there
    holes = v.copy()
    holes[20, 300:] = 0.01  # a quarter of the pixels see through holes to plane 45, their best plane
    holes[45, 300:] = 0.05
    assert confirmed([20, 45], owned_votes(holes), 2) == [20, 45]


def test_pixel_votes_average_to_the_agreement_votes():
    rng = np.random.default_rng(7)
    t = rng.uniform(0, 1, (25, 6, 5)).astype(np.float32)
    t[3, 2, 2] = np.nan
    pv = pixel_votes(t, 2)
    assert pv.shape == (25, 30) and np.all(np.isfinite(pv)) and np.all(pv >= 0)
    np.testing.assert_allclose(pv.mean(axis=1), agreement_votes(t, 2), rtol=1e-6)


def test_vote_curves_in_chunks_equal_the_whole_arrays(monkeypatch):
    from peeropt._autofocus import split

    rng = np.random.default_rng(8)
    t = rng.uniform(0, 1, (40, 9, 11)).astype(np.float32)
    t[5, 3, 4] = np.nan
    monkeypatch.setattr(split, "PIXEL_CHUNK", 7)  # 99 pixels: 15 chunks, the last one short
    mean, owned = split.vote_curves(t, 3)
    pv = pixel_votes(t, 3)
    np.testing.assert_allclose(mean, pv.mean(axis=1, dtype=np.float64), rtol=1e-6)
    np.testing.assert_allclose(owned, owned_votes(pv), rtol=1e-6)
    assert split.vote_curves(t, 3, owned=False)[1] is None


def test_peak_offset_is_the_parabolas_vertex():
    x = np.arange(9, dtype=np.float64)
    votes = -((x - 4.3) ** 2)
    assert peak_offset(votes, 4) == pytest.approx(0.3, abs=1e-9)
    assert peak_offset(votes, 0) == 0.0 and peak_offset(np.zeros(9), 4) == 0.0


def test_downsampled_recording_keeps_the_pixel_centre_convention():
    rng = np.random.default_rng(4)
    t = np.stack([np.linspace(-0.1, 0.1, 5), np.zeros(5), np.zeros(5)], -1)
    rec = _line_recording(t, width=61, height=37)
    rec = po.Recording(images=rng.integers(0, 255, (5, 37, 61, 3), dtype=np.uint8), rotation=rec.rotation,
                       translation=rec.translation, fx=rec.fx, fy=rec.fy, cx=rec.cx + 2.0, cy=rec.cy - 1.0)
    small, s = downsampled(rec, 20 * 12)
    assert s == 4 and small.images.shape == (5, 9, 15, 1) and small.images.dtype == np.float32
    grey = rec.images[2].astype(np.float32).mean(axis=-1)
    np.testing.assert_allclose(small.images[2, ..., 0], cv2.resize(grey, (15, 9), interpolation=cv2.INTER_AREA),
                               rtol=1e-6)
    X = np.array([0.05, -0.02, 1.0])  # a point in front of image 2 (camera frame = world frame here)
    u_full = rec.fx[2] * X[0] / X[2] + rec.cx[2]
    u_small = small.fx[2] * X[0] / X[2] + small.cx[2]
    assert u_small == pytest.approx((u_full + 0.5) * 15 / 61 - 0.5, abs=1e-9)


def test_layer_round_trip_keeps_the_detector():
    lay = Layer(index=3, distance=2.5, disparity_px=7.0, vote=0.1, significance=9.0, role="target", method="split")
    assert Layer.from_dict(lay.to_dict()) == lay
    old = {k: v for k, v in lay.to_dict().items() if k != "method"}  # results written before the field
    assert Layer.from_dict(old).method == "consistency"


@pytest.fixture(scope="module")
def dense_scene():
    # An independent evaluation scene (tuning set, scene 72): a grey noise target at 5.5 m behind leaves of
    # density 0.68 at 0.45 m, 20 views on a line, 160 x 120.
    return make_scene(1, 72)


def test_split_aperture_finds_a_target_the_consistency_vote_misses(dense_scene):
    rec, truth = dense_scene
    f_a = truth["focal_px"] * truth["aperture"]

    def err(r):
        return abs(1 / r.distance - 1 / truth["distance"]) * f_a

    r = po.autofocus(rec, split=True)
    assert err(r) <= 1.0, (r.distance, truth["distance"], r.reason)
    target = r.layers[r.chosen_peak]
    assert target.role == "target" and target.method == "split"
    assert "split-aperture" in r.reason
    assert any(lay.method == "consistency" and lay.role == "occluder" for lay in r.layers)
    assert po.AutofocusResult.from_dict(r.to_dict()).layers == r.layers
    alone = po.autofocus(rec)  # the default, the consistency layers alone, takes the leaves
    assert err(alone) > 10.0 and all(lay.method == "consistency" for lay in alone.layers)
    # other rules do not run it
    nearest = po.autofocus(rec, split=True, rule="nearest")
    assert all(lay.method == "consistency" for lay in nearest.layers)


def test_weak_split_layers_do_not_override(monkeypatch):
    # a split layer beyond the consistency choice but below SPLIT_MIN_SIGNIFICANCE leaves the choice alone
    from types import SimpleNamespace

    base = Layer(index=10, distance=2.0, disparity_px=20.0, vote=0.1, significance=30.0)
    weak = Layer(index=30, distance=6.0, disparity_px=6.0, vote=0.01, significance=search.SPLIT_MIN_SIGNIFICANCE - 0.1)
    sweep = SimpleNamespace(layers=(weak,), votes=np.zeros(40))
    merged, chosen, reason, offset = search._with_split((base,), 0, "why", sweep)
    assert merged[chosen] == base and offset == 0.0 and "none farther" in reason
    strong = Layer(index=30, distance=6.0, disparity_px=6.0, vote=0.01, significance=search.SPLIT_MIN_SIGNIFICANCE)
    votes = np.zeros(40)
    votes[29:32] = [0.5, 1.0, 0.7]
    merged, chosen, reason, offset = search._with_split((base,), 0, "why", SimpleNamespace(layers=(strong,),
                                                                                           votes=votes))
    assert merged[chosen].method == "split" and merged[chosen].index == 30
    assert offset == pytest.approx(0.5 * (0.5 - 0.7) / (0.5 - 2.0 + 0.7))
    assert [lay.disparity_px for lay in merged] == [20.0, 6.0]  # nearest first
    # without any consistency layer the split layer is taken
    merged, chosen, reason, _ = search._with_split((), None, "", SimpleNamespace(layers=(strong,), votes=votes))
    assert merged[chosen].method == "split" and "no consistency layer" in reason
