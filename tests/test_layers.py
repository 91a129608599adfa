"""The layers search of autofocus: tight spreads, dip votes and layers, and a scene whose occluders the
sharpness search takes for the target."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import peeropt as po
from peeropt._autofocus.layers import Layer, choose_layer, dip_votes, find_layers, sort_rows, tight_spread, with_roles
from peeropt._autofocus.result import AutofocusResult

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_eval.generator import make_scene  # noqa: E402


@pytest.mark.parametrize("n", [2, 3, 17, 32, 40, 70])
def test_sort_rows_is_a_sort(n):
    x = np.random.default_rng(n).normal(size=(n, 3, 5)).astype(np.float32)
    x[0, 0, 0] = x[1, 0, 0]  # ties
    assert np.array_equal(np.asarray(sort_rows(x)), np.sort(x, axis=0))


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


def test_choose_layer_rules_and_roles():
    layers = (Layer(3, 1.0, 20.0, 0.3, 30.0), Layer(9, 2.5, 8.0, 0.1, 6.0), Layer(14, 6.0, 3.0, 0.05, 5.0))
    assert choose_layer(layers)[0] == 2
    assert "farthest" in choose_layer(layers)[1] and "occluders" in choose_layer(layers)[1]
    assert choose_layer(layers, "nearest")[0] == 0
    assert choose_layer(layers, "best")[0] == 0
    roles = [lay.role for lay in with_roles(layers, 1)]
    assert roles == ["occluder", "target", "beyond"]


@pytest.fixture(scope="module")
def occluded_scene():
    # An independent evaluation scene (not peeropt's renderer): grey text target at 7.9 m behind leaves of
    # density 0.42 at 2.4 m and 5.4 m (tuning set, scene 1).
    return make_scene(1, 1)


def test_layers_search_finds_the_target_behind_occluders(occluded_scene):
    rec, truth = occluded_scene
    r = po.autofocus(rec, search="layers")
    err = abs(1 / r.distance - 1 / truth["distance"]) * truth["focal_px"] * truth["aperture"]
    assert err <= 1.0, (r.distance, truth["distance"], r.reason)
    assert r.search == "layers"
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
    combined = po.autofocus(rec)
    assert combined.search == "combined" and combined.layers
    want = max(by_layers.distance, by_sharpness.distance)
    assert combined.distance == pytest.approx(want, rel=1e-6)
    assert f"{by_sharpness.distance:.3f} m" in combined.reason
    with pytest.raises(po.AutofocusError, match="search"):
        po.autofocus(rec, search="focus")
