"""The layers search of autofocus: tight spreads, dip votes and layers, and a scene whose occluders the
sharpness search takes for the target."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import peeropt as po
from peeropt._autofocus.layers import (
    Layer,
    aggregate_spreads,
    choose_layer,
    dip_votes,
    find_layers,
    sort_rows,
    surfaces,
    sweep_views,
    tight_spread,
    with_roles,
)
from peeropt._autofocus.result import AutofocusResult

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_eval.generator import make_scene  # noqa: E402


@pytest.mark.parametrize("n", [2, 3, 17, 31, 32, 40, 64, 70])
def test_sort_rows_is_a_sort(n):
    x = np.random.default_rng(n).normal(size=(n, 3, 5)).astype(np.float32)
    x[0, 0, 0] = x[1, 0, 0]  # ties
    x[-1, 1, 2] = np.finfo(np.float32).max  # the padding's value among the data
    assert np.array_equal(np.asarray(sort_rows(x)), np.sort(x, axis=0))
    assert np.array_equal(np.asarray(jax.jit(sort_rows)(x[:, 0, 0])), np.sort(x[:, 0, 0]))  # one value per row


def _spread_reference(values, valid, fraction):
    n, *rest = values.shape
    out = np.full(rest, np.nan)
    for idx in np.ndindex(*rest):
        v = np.sort(values[(slice(None),) + idx][valid[(slice(None),) + idx]])
        if len(v) < 3:
            continue
        k = max(3, int(np.ceil(fraction * len(v))))
        out[idx] = min(v[i + k - 1] - v[i] for i in range(len(v) - k + 1))
    return out


def test_tight_spread_matches_a_reference_with_invalid_samples():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(11, 5, 7)).astype(np.float32)
    valid = rng.random((11, 5, 7)) > 0.3
    valid[:, 0, 0] = False
    valid[:2, 0, 1] = True
    valid[2:, 0, 1] = False  # 2 samples: undefined
    for fraction in (0.25, 0.6):
        got = np.asarray(tight_spread(values, valid, fraction))
        want = _spread_reference(values, valid, fraction)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)], rtol=1e-6)


def test_a_quarter_of_agreeing_views_is_a_tight_spread():
    # 12 views: 3 agree to 1e-3, the others scattered over [0, 1]: the tight spread is the agreeing three's.
    rng = np.random.default_rng(1)
    values = np.concatenate([0.5 + 1e-3 * rng.random((3, 4)), rng.random((9, 4))]).astype(np.float32)
    spread = np.asarray(tight_spread(values, np.ones_like(values, bool), 0.25))
    assert np.all(spread <= 1.1e-3)


def test_dip_votes_peak_where_pixels_agree():
    # 40 planes, 6 x 8 pixels: two thirds of the pixels dip at plane 25, the rest at plane 10 (shallower).
    planes = np.arange(40, dtype=np.float64)[:, None, None]
    spreads = np.ones((40, 6, 8)) * (0.2 + 0.01 * np.abs(planes - 25))
    spreads[:, :2] = 0.2 + 0.004 * np.abs(planes - 10)
    votes = dip_votes(spreads, k=4)
    assert int(np.argmax(votes)) == 25
    sig, idx = find_layers(votes + 1e-4 * np.random.default_rng(2).random(40))
    assert idx == [10, 25]
    assert sig[25] > sig[10] > 4


def _dip_votes_reference(spreads, k):
    """dip_votes by its definition, pixel by pixel and plane by plane."""
    t = np.asarray(spreads, np.float64).reshape(len(spreads), -1)
    n, p = t.shape
    votes = np.zeros(n)
    for i in range(1, n - 1):
        for j in range(p):
            if not (t[i, j] <= t[i - 1, j] and t[i, j] <= t[i + 1, j]):
                continue
            around = [t[m, j] for m in (i - k, i + k) if 0 <= m < n and not np.isnan(t[m, j])]
            if around and (min(around) - t[i, j]) > 0:
                votes[i] += (min(around) - t[i, j]) / (min(around) + 1e-3)
    return votes / p


def test_aggregate_spreads_matches_a_windowed_mean_of_the_valid_spreads():
    rng = np.random.default_rng(4)
    spreads = rng.uniform(size=(3, 7, 11)).astype(np.float32)  # asymmetric: 7 rows, 11 columns
    spreads[rng.uniform(size=spreads.shape) < 0.2] = np.nan
    got = aggregate_spreads(spreads, 5)
    want = np.full_like(spreads, np.nan)
    for k, r, c in np.ndindex(*spreads.shape):
        if np.isfinite(spreads[k, r, c]):
            win = spreads[k, max(r - 2, 0):r + 3, max(c - 2, 0):c + 3]
            want[k, r, c] = np.nanmean(win)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.array_equal(np.isnan(got), np.isnan(spreads))  # invalid pixels still vote nowhere
    np.testing.assert_array_equal(aggregate_spreads(spreads, 1), spreads)


def test_aggregated_spreads_drop_the_false_layers_of_noisy_pixels():
    # 48 planes, 40 x 56 pixels: every pixel's spread dips by 0.1 at plane 30 under noise of 0.3 per plane (a faint
    # target): single pixels' local minima make a false layer; their 5 x 5 averages leave the one at plane 30.
    rng = np.random.default_rng(7)
    planes = np.arange(48)[:, None, None]
    spreads = (1.0 - 0.1 * np.exp(-0.5 * ((planes - 30) / 1.5) ** 2) + rng.normal(0, 0.3, (48, 40, 56))
               ).astype(np.float32)
    alone = find_layers(dip_votes(spreads, 4), margin=4)[1]
    together = find_layers(dip_votes(aggregate_spreads(spreads, 5), 4), margin=4)[1]
    assert any(abs(i - 30) > 1 for i in alone)
    assert together == [30]


def test_aliases_are_weak_layers_at_half_pixel_shifts_of_a_strong_one():
    from peeropt._autofocus.layers import aliases
    from peeropt._autofocus.search import view_aux
    from peeropt._integrate.api import resolve_view
    from peeropt._scenes.synthetic import plane_recording, random_texture

    # 9 cameras on a regular 30 cm line, 96 x 64 pixels: a layer at 8 px of disparity across the aperture moves
    # each view's point by 0.5 px per camera step at 4 and 12 px (aliases), by 0.34 px at 5.3 px (not one).
    rec, _ = plane_recording(width=96, height=64, samples=9, aperture=0.3, distance=4.0,
                             texture=random_texture(0, cell=0.02))
    view = resolve_view(rec, None)
    aux = view_aux(view, None, "plane")
    fa = float(view.intrinsics.fx) * 0.3
    u = np.array([12.0, 8.0, 5.3, 4.0]) / fa  # near to far
    idx = [0, 1, 2, 3]
    weak = np.array([0.03, 0.9, 0.03, 0.03])
    assert aliases(rec.cameras(), view, u, weak, idx, aux, kind="plane") == {0, 3}
    # not weaker by ALIAS_RATIO: kept
    assert aliases(rec.cameras(), view, u, np.array([0.5, 0.9, 0.5, 0.5]), idx, aux, kind="plane") == set()


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_strided_view_is_every_stride_th_pixel_of_the_view(stride):
    from peeropt._autofocus.layers import strided_view
    view = po.Camera(po.Intrinsics(40.0, 44.0, 18.3, 10.6, 37, 22), po.Pose(np.eye(3), np.zeros(3)))
    sv = strided_view(view, stride)
    w, h = sv.intrinsics.width, sv.intrinsics.height
    assert (w, h) == (36 // stride + 1, 21 // stride + 1)
    pts = np.random.default_rng(stride).normal(size=(50, 3)) + np.array([0.0, 0.0, 5.0])
    uv, _ = view.intrinsics.project(pts)
    uv_s, _ = sv.intrinsics.project(pts)
    ox, oy = (36 - stride * (w - 1)) // 2, (21 - stride * (h - 1)) // 2
    np.testing.assert_allclose(np.asarray(uv), np.asarray(uv_s) * stride + np.array([ox, oy]), atol=1e-4)
    # the grid is centred: its first and last columns (rows) are as far from the view's edges (within a pixel)
    assert abs(ox - (36 - ox - stride * (w - 1))) <= 1 and abs(oy - (21 - oy - stride * (h - 1))) <= 1


@pytest.mark.parametrize("numba", [True, False])
@pytest.mark.parametrize("k", [1, 3])
def test_dip_votes_match_their_definition(k, numba, monkeypatch):
    from peeropt._autofocus import layers

    if numba:
        pytest.importorskip("numba", reason="the numba kernel needs numba")
    else:  # the numpy version of a machine without numba
        monkeypatch.setattr(layers, "_numba_installed", lambda: False)
    rng = np.random.default_rng(k)
    spreads = rng.uniform(size=(23, 5, 7)).astype(np.float32)
    spreads[rng.uniform(size=spreads.shape) < 0.1] = np.nan  # pixels with too few samples
    np.testing.assert_allclose(dip_votes(spreads, k), _dip_votes_reference(spreads, k), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("n, view", [(300, 7), (300, None), (31, 30), (100, 99), (12, 3)])
def test_sweep_views_keep_the_view_and_a_second_choice_keeps_them_all(n, view):
    use = sweep_views(n, view, max_views=30)
    ref = n // 2 if view is None else view
    assert ref in use and len(use) <= 31 and np.all(np.diff(use) > 0)
    if n > 31:
        assert use[0] == 0 and use[-1] == n - 1  # spread over the whole recording
        assert np.max(np.diff(use)) <= np.ceil((n - 1) / 29)
    else:
        np.testing.assert_array_equal(use, np.arange(n))
    # The layers search subsets the recording to `use`, whose consistency images choose again among them.
    sub_ref = int(np.flatnonzero(use == ref)[0])
    np.testing.assert_array_equal(sweep_views(len(use), sub_ref, max_views=30), np.arange(len(use)))


def test_choose_layer_rules_and_roles():
    layers = (Layer(3, 1.0, 20.0, 0.3, 30.0), Layer(9, 2.5, 8.0, 0.1, 6.0), Layer(14, 6.0, 3.0, 0.05, 5.0))
    assert choose_layer(layers)[0] == 2
    assert "farthest" in choose_layer(layers)[1] and "occluders" in choose_layer(layers)[1]
    assert choose_layer(layers, "nearest")[0] == 0
    assert choose_layer(layers, "best")[0] == 0
    roles = [lay.role for lay in with_roles(layers, 1)]
    assert roles == ["occluder", "target", "beyond"]


def test_layers_of_one_surface_are_grouped():
    # Disparities 20 | 8.8, 8.0, 7.25 (chained steps of 0.8 and 0.75 px: one surface) | 1.2 (at infinity).
    layers = (Layer(3, 1.0, 20.0, 0.3, 30.0), Layer(8, 2.1, 8.8, 0.05, 4.0), Layer(9, 2.5, 8.0, 0.1, 9.0),
              Layer(10, 3.0, 7.25, 0.04, 3.5), Layer(14, 16.0, 1.2, 0.2, 50.0))
    assert surfaces(layers, [0, 1, 2, 3, 4], gap_px=1.0) == [[0], [1, 2, 3], [4]]
    assert surfaces(layers, [3, 2, 1, 0], gap_px=0.77) == [[0], [1], [2, 3]]
    assert surfaces(layers, [0, 1, 2, 3], gap_px=0.5) == [[0], [1], [2], [3]]
    pick, reason = choose_layer(layers)
    assert pick == 2  # the strongest layer of the farthest surface, not its farthest layer (7.25 px)
    assert "2 other layer(s)" in reason and "infinity" in reason
    assert choose_layer(layers, "nearest")[0] == 0
    assert choose_layer(layers, "best")[0] == 0  # the layer at infinity is not taken while others exist
    roles = [lay.role for lay in with_roles(layers, pick)]
    assert roles == ["occluder", "surface", "target", "surface", "infinity"]


def test_marginal_layers_are_weak_and_barely_significant():
    from peeropt._autofocus.layers import marginal

    votes = np.array([0.0, 0.20, 0.0, 0.012, 0.0, 0.015, 0.0, 0.05])
    sig = np.array([0.0, 90.0, 0.0, 3.8, 0.0, 12.0, 0.0, 3.5])
    # 3: weak (0.06 x the strongest) and barely significant; 5: as weak but clearly significant (a faint
    # target behind a strong occluder); 7: barely significant but a quarter of the strongest
    assert marginal(votes, sig, [1, 3, 5, 7]) == {3}
    assert marginal(votes, sig, [3, 7]) == set()  # beside each other neither is weak
    assert marginal(votes, sig, []) == set()


@pytest.fixture(scope="module")
def occluded_scene():
    # An independent evaluation scene (not peeropt's renderer): grey text target at 7.9 m behind leaves of
    # density 0.42 at 2.4 m and 5.4 m (tuning set, scene 1).
    return make_scene(1, 1)


def test_layers_search_finds_the_target_behind_occluders(occluded_scene):
    rec, truth = occluded_scene
    r = po.autofocus(rec)  # the default search is the layers search
    err = abs(1 / r.distance - 1 / truth["distance"]) * truth["focal_px"] * truth["aperture"]
    assert err <= 1.0, (r.distance, truth["distance"], r.reason)
    assert r.search == "layers" and r.warnings == (), r.warnings  # a strong target layer inside the sweep
    roles = [lay.role for lay in r.layers]
    assert roles[-1] == "target" and "occluder" in roles
    # every layer of the scene in front of the target is among the occluder layers (within 2 px)
    f_a = truth["focal_px"] * truth["aperture"]
    occ = [abs(1 / lay.distance - 1 / truth["layers"][1]["distance"]) * f_a for lay in r.layers]
    assert min(occ) <= 2.0
    again = AutofocusResult.from_dict(r.to_dict())
    assert again.layers == r.layers and again.search == "layers"


def test_combined_search_takes_the_farther_of_layers_and_sharpness(occluded_scene):
    rec, truth = occluded_scene
    by_layers = po.autofocus(rec, search="layers")
    by_sharpness = po.autofocus(rec, search="sharpness")
    assert by_sharpness.search == "sharpness" and by_sharpness.layers == ()
    combined = po.autofocus(rec, search="combined")
    assert combined.search == "combined" and combined.layers
    want = max(by_layers.distance, by_sharpness.distance)
    assert combined.distance == pytest.approx(want, rel=1e-6)
    assert f"{by_sharpness.distance:.3f} m" in combined.reason
    with pytest.raises(po.AutofocusError, match="search"):
        po.autofocus(rec, search="focus")


def _maps_reference(values, alpha, maps, hit, width, height, fraction):
    """Tight spreads of plane-map samples in float64 numpy (the CPU kernel's definition, sample by sample)."""
    m_images = maps.shape[1]
    out = np.full(hit.shape, np.nan)
    for b in range(maps.shape[0]):
        for r, c in zip(*np.nonzero(hit[b])):
            samples = []
            for i in range(m_images):
                m = maps[b, i].astype(np.float64)
                x, y, z, front = m @ np.array([c, r, 1.0])
                if front <= 0:
                    continue
                x, y = x / z, y / z
                if not (0 <= x <= width - 1 and 0 <= y <= height - 1):
                    continue
                x0, y0 = min(np.floor(x), width - 2), min(np.floor(y), height - 2)
                fu, fv = x - x0, y - y0
                k = int(y0) * width + int(x0)
                taps = values[i, [k, k + 1, k + width, k + width + 1]].astype(np.float64)
                if alpha is not None:
                    a = alpha[i, [k, k + 1, k + width, k + width + 1]].astype(np.float64)
                    wa = (a[0] + fu * (a[1] - a[0])) * (1 - fv) + (a[2] + fu * (a[3] - a[2])) * fv
                    if wa < 0.5:
                        continue
                    taps = taps * a
                s = (taps[0] + fu * (taps[1] - taps[0])) * (1 - fv) + (taps[2] + fu * (taps[3] - taps[2])) * fv
                samples.append(s / wa if alpha is not None else s)
            out[b, r, c] = _spread_reference(np.array(samples), np.ones(len(samples), bool), fraction) \
                if len(samples) >= 3 else np.nan
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 11, 13, 16])
def test_sorting_network_sorts_every_zero_one_input(n):
    """A comparator network sorts every input iff it sorts every 0/1 input (Knuth's 0-1 principle): all 2^n of
    them, for sizes that are and are not powers of two (the pruned comparators)."""
    pytest.importorskip("numba", reason="the CPU kernel needs numba")
    from peeropt._autofocus.spread_cpu import sorting_network

    net = sorting_network(n)
    assert net.ndim == 2 and net.shape[1] == 2 and np.all(net[:, 0] < net[:, 1]) and np.all(net < n)
    x = ((np.arange(2 ** n)[:, None] >> np.arange(n)) & 1).astype(np.int8)  # every 0/1 input, one per row
    for i, j in net:
        lo, hi = np.minimum(x[:, i], x[:, j]), np.maximum(x[:, i], x[:, j])
        x[:, i], x[:, j] = lo, hi
    assert np.all(np.diff(x, axis=1) >= 0)


@pytest.mark.parametrize("n", [30, 60])
def test_sorting_network_sorts_the_view_counts_used(n):
    pytest.importorskip("numba", reason="the CPU kernel needs numba")
    from peeropt._autofocus.spread_cpu import sorting_network

    net = sorting_network(n)
    x = np.random.default_rng(n).normal(size=(500, n))
    x[:, ::7] = x[:, 1:2]  # ties
    want = np.sort(x, axis=1)
    for i, j in net:
        lo, hi = np.minimum(x[:, i], x[:, j]), np.maximum(x[:, i], x[:, j])
        x[:, i], x[:, j] = lo, hi
    np.testing.assert_array_equal(x, want)
    assert len(sorting_network(30)) < 240  # fewer comparators than the bitonic network of 32 (240)


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("m_images", [7, 16])
def test_cpu_spread_kernel_matches_a_reference(masked, m_images):
    pytest.importorskip("numba", reason="the CPU kernel needs numba")
    from peeropt._autofocus.spread_cpu import plane_spreads

    rng = np.random.default_rng(3)
    width, height, hv, wv = 13, 9, 6, 11  # asymmetric sizes: rows and columns cannot swap
    values = rng.uniform(size=(m_images, height * width)).astype(np.float32)
    alpha = (rng.uniform(size=values.shape) > 0.3).astype(np.float32) if masked else None
    # random homographies that map most of the view into each image, some pixels outside or behind
    maps = np.zeros((2, m_images, 4, 3), np.float32)
    for b in range(2):
        for i in range(m_images):
            h = np.array([[1.05, 0.05, 0.3], [0.02, 1.1, 0.4], [0.001, 0.002, 1.0]]) \
                + rng.normal(0, [[0.05, 0.02, 0.8], [0.02, 0.05, 0.8], [0.002, 0.002, 0.02]])
            front = np.array([0.0, 0.0, 1.0]) if i else np.array([-0.2, 0.0, 1.0])  # image 0: some pixels behind
            maps[b, i] = np.concatenate([h, front[None]], 0)
    hit = rng.uniform(size=(2, hv, wv)) > 0.1
    got = plane_spreads(values, alpha, maps, hit, width, height, 0.25)
    want = _maps_reference(values, alpha, maps, hit, width, height, 0.25)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.isfinite(got).sum() > 0.5 * got.size
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], atol=2e-6)


@pytest.mark.parametrize("kind", ["plane", "world-plane"])
def test_cpu_spreads_match_the_xla_path(kind):
    """The numba kernel against `spread_planes` on a recording with turned cameras and masks: the same spreads
    but where a sample lies on an image's border (the two paths round the projection differently there)."""
    import dataclasses

    from peeropt._autofocus.evaluation import evaluation_setup
    from peeropt._autofocus.layers import _sweep_inputs, sweep_spreads
    from peeropt._autofocus.search import resolve_target, view_aux
    from peeropt._refine.corrections import rodrigues_np

    pytest.importorskip("numba", reason="the CPU kernel needs numba")
    rec, _ = po.plane_recording(width=48, height=40, samples=9, aperture=0.6, distance=4.0,
                                texture=po.random_texture(0, cell=0.05), dtype=np.uint8)
    rng = np.random.default_rng(1)
    rec = dataclasses.replace(rec, rotation=rec.rotation @ rodrigues_np(rng.normal(0, 0.02, (len(rec), 3))),
                              translation=rec.translation + rng.normal(0, 0.02, (len(rec), 3)))
    rec = rec.with_masks((rng.uniform(size=rec.images.shape[:3]) > 0.2).astype(np.float32))
    vi, cam, _ = resolve_target(rec, None, None)
    images, cameras, alpha, view_s, _ = evaluation_setup(rec, cam, None, 48 * 40, None)
    src, a, cams, h, w = _sweep_inputs(images, alpha, cameras, vi)
    aux = view_aux(cam, None, kind)
    u = np.linspace(1 / 2.5, 1 / 9.0, 12)
    x = sweep_spreads(src, a, cams, view_s, u, aux, kind=kind, width=w, height=h, batch=5, method="xla")
    y = sweep_spreads(src, a, cams, view_s, u, aux, kind=kind, width=w, height=h, batch=5, method="cpu")
    assert x.shape == y.shape == (12, 40, 48)
    same = (np.isnan(x) & np.isnan(y)) | (np.abs(x - y) <= 1e-4)
    # The differences are at the view's border rows and columns, where a sample lands on an image's edge and
    # the paths' roundings decide differently whether it is inside; how many depends on the CPU (under 2 % of the
    # pixels on one with AVX-512, 2.3 % on one without), so the interior is held to agreement and the whole
    # to most of it.
    assert same[:, 2:-2, 2:-2].mean() >= 0.999, same[:, 2:-2, 2:-2].mean()
    assert same.mean() >= 0.95, same.mean()
    assert np.isfinite(x).mean() > 0.5


def test_polish_windows_hold_every_sample_and_give_the_whole_images_spreads():
    """The polish reads a window of each image (`source_crops`): every sample of the view on the planes
    between the sweep's first and last lies inside its window with the blur's reach to spare, the windows are
    smaller than the images, and the spreads from the windows are those from the whole images (to float32
    rounding of the moved principal points)."""
    import dataclasses

    from peeropt._autofocus.evaluation import cropped_view
    from peeropt._autofocus.layers import _batch_planes, _sweep_inputs, source_crops, sweep_spreads
    from peeropt._autofocus.search import resolve_target, view_aux
    from peeropt._autofocus.spread_cpu import sweep_planes_np
    from peeropt._refine.corrections import rodrigues_np

    rec, _ = po.plane_recording(width=160, height=120, samples=9, aperture=0.6, distance=4.0,
                                texture=po.random_texture(0, cell=0.02), dtype=np.uint8)
    rng = np.random.default_rng(3)
    rec = dataclasses.replace(rec, rotation=rec.rotation @ rodrigues_np(rng.normal(0, 0.02, (len(rec), 3))))
    rec = rec.with_masks((rng.uniform(size=rec.images.shape[:3]) > 0.1).astype(np.float32))
    vi, cam, _ = resolve_target(rec, None, None)
    view = cropped_view(cam, (50, 40, 48, 32))  # an off-centre, asymmetric window of the view
    images, cameras, alpha = np.asarray(rec.images), rec.cameras(), rec.masks
    aux = view_aux(view, None, "plane")
    u = np.linspace(1 / 3.6, 1 / 4.4, 9)
    crops = source_crops(cameras, view, _batch_planes(np.asarray([u[0], u[-1]], np.float32), aux, kind="plane"),
                         160, 120)
    assert crops is not None
    x0, y0, w, h = crops
    assert w * h < 0.8 * 160 * 120 and len(x0) == len(rec)
    maps, hit = sweep_planes_np(cameras, view, _batch_planes(u, aux, kind="plane"), 48, 32)
    us, vs = np.meshgrid(np.arange(48.0), np.arange(32.0))
    p = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)])
    q = maps.astype(np.float64) @ p  # (planes, images, 4, pixels)
    iu, iv = q[:, :, 0] / q[:, :, 2], q[:, :, 1] / q[:, :, 2]
    inside = (iu >= 0) & (iu <= 159) & (iv >= 0) & (iv <= 119)
    assert inside.mean() > 0.9
    reach = 3  # the blur's kernel radius at BLUR = 0.7 px
    for j in range(len(rec)):
        a, b = iu[:, j][inside[:, j]], iv[:, j][inside[:, j]]
        assert a.min() >= x0[j] + reach or x0[j] == 0
        assert a.max() <= x0[j] + w - 1 - reach or x0[j] + w == 160
        assert b.min() >= y0[j] + reach or y0[j] == 0
        assert b.max() <= y0[j] + h - 1 - reach or y0[j] + h == 120
    whole = _sweep_inputs(images, alpha, cameras, vi)
    windows = _sweep_inputs(images, alpha, cameras, vi, view, (u[0], u[-1]), aux, "plane")
    assert (windows[3], windows[4]) == (h, w) and (whole[3], whole[4]) == (120, 160)
    got, want = (sweep_spreads(s_, a_, c_, view, u, aux, kind="plane", width=w_, height=h_, batch=9, method="xla")
                 for s_, a_, c_, h_, w_ in (windows, whole))
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.isfinite(got).mean() > 0.9
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], atol=2e-4)


def test_xla_spreads_batched_at_once_equal_one_plane_at_a_time(monkeypatch):
    """`SPREAD_BATCHING = "vmap"` (a batch of planes in one set of kernels) gives the spreads of "map"."""
    from peeropt._autofocus import layers as L
    from peeropt._autofocus.evaluation import evaluation_setup
    from peeropt._autofocus.search import resolve_target, view_aux

    rec, _ = po.plane_recording(width=48, height=40, samples=9, aperture=0.6, distance=4.0,
                                texture=po.random_texture(0, cell=0.05), dtype=np.uint8)
    vi, cam, _ = resolve_target(rec, None, None)
    images, cameras, alpha, view_s, _ = evaluation_setup(rec, cam, None, 48 * 40, None)
    src, a, cams, h, w = L._sweep_inputs(images, alpha, cameras, vi)
    aux = view_aux(cam, None, "plane")
    u = np.linspace(1 / 2.5, 1 / 9.0, 7)
    got = {}
    for batching in ("map", "vmap"):
        monkeypatch.setattr(L, "SPREAD_BATCHING", batching)
        got[batching] = L.sweep_spreads(src, a, cams, view_s, u, aux, kind="plane", width=w, height=h, batch=4,
                                        method="xla")
    assert np.isfinite(got["map"]).mean() > 0.5
    np.testing.assert_array_equal(got["map"], got["vmap"])
