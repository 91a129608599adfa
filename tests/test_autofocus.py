"""Autofocus recovers the surfaces it was given: planes, occluded planes, tilted planes, cylinders.

All recordings are 96 x 64 pixels with 9 views, so the sweep and each refinement compile once. The tests of the
sharpness search's stages pass `search="sharpness"` (`SHARP`); the layers search has its own tests in
tests/test_layers.py, and the shape kinds here run on it by default.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import peeropt as po
from peeropt._autofocus import peaks as af_peaks
from peeropt._autofocus import search as af_search
from peeropt._autofocus.errors import AutofocusError
from peeropt._autofocus.options import AutofocusOptions
from peeropt._autofocus.polish import polish_peak, polish_window
from peeropt._autofocus.result import AutofocusResult, Peak, build_peaks, result_to_dict
from peeropt._autofocus.roi import check_roi
from peeropt._autofocus.search import autofocus, find_peaks
from peeropt._autofocus.sweep import detrend_sweep, extend_sweep, score_planes, sweep, sweep_range
from peeropt._scenes.synthetic import bars_occluder, plane_recording, random_texture

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_scenes import SceneSpec, render  # noqa: E402

VIEWS = 9
SHARP = {"search": "sharpness"}
# Tolerances of the issue: the one-pixel synthetic depth of field, 2 degrees of tilt, 10 % of a radius.
DOF_PX = 1.0
TILT_DEG = 2.0
RADIUS_REL = 0.10


def _dof_px(distance, truth, f, aperture):
    """|1/z - 1/z_true| in pixels of disparity across the aperture (1 = the synthetic depth of field)."""
    return abs(1.0 / distance - 1.0 / truth) * f * aperture


@pytest.fixture(scope="module")
def plane_scene():
    return render(SceneSpec(kind="plane", distance=4.0, aperture=0.3, images=VIEWS, seed=1))


def test_plane_recovered_within_depth_of_field(plane_scene):
    rec, truth = plane_scene
    r = autofocus(rec, near=1.0, far=20.0, **SHARP)
    assert _dof_px(r.distance, 4.0, truth["focal_px"], truth["aperture"]) <= DOF_PX
    assert r.kind == "plane" and r.surface.frame == "view"
    assert r.peaks[r.chosen_peak].converged
    # The sweep is uniform in inverse distance at about one pixel of disparity per step.
    du = np.diff(1.0 / r.sweep_distances)
    assert np.allclose(du, du[0], rtol=1e-6)
    assert abs(abs(du[0]) * truth["focal_px"] * truth["aperture"] - 1.0) < 0.1
    assert r.evaluations >= len(r.sweep_distances)


def test_two_layers_report_both_peaks_and_pick_the_target_behind():
    f = 48 / math.tan(math.radians(25))
    rec, _ = plane_recording(samples=VIEWS, aperture=0.3, distance=4.0, texture=random_texture(0, cell=0.1),
                             occluder=(2.0, bars_occluder(0.03, 0.1), 0.2))
    r = autofocus(rec, near=1.0, far=20.0, **SHARP)
    near_ok = [p for p in r.peaks if _dof_px(p.distance, 2.0, f, 0.3) <= DOF_PX]
    far_ok = [p for p in r.peaks if _dof_px(p.distance, 4.0, f, 0.3) <= DOF_PX]
    assert near_ok and far_ok, [(p.distance, p.score) for p in r.peaks]
    assert _dof_px(r.distance, 4.0, f, 0.3) <= DOF_PX
    assert "farthest" in r.reason
    # The other rule takes the occluder when it scores best.
    best = max(r.peaks, key=lambda p: p.score)
    r_best = autofocus(rec, near=1.0, far=20.0, rule="best", **SHARP)
    assert r_best.peaks[r_best.chosen_peak].distance == pytest.approx(best.distance)


def test_tilted_plane_tilt_within_two_degrees():
    rec, truth = render(SceneSpec(kind="tilted-plane", distance=3.0, tilt_x_deg=15.0, tilt_y_deg=-25.0,
                                  aperture=1.0, images=VIEWS, seed=2))
    r = autofocus(rec, surface="tilted-plane", near=1.5, far=10.0)
    n = np.asarray(r.surface.normal, np.float64)
    n = n / np.linalg.norm(n)
    # Plane.at_distance: n = Ry(tilt_y) Rx(tilt_x) e_z = (cos(tx) sin(ty), -sin(tx), cos(tx) cos(ty)).
    tilt_x = math.degrees(math.asin(-n[1]))
    tilt_y = math.degrees(math.atan2(n[0], n[2]))
    assert abs(tilt_x - 15.0) <= TILT_DEG and abs(tilt_y + 25.0) <= TILT_DEG, (tilt_x, tilt_y)
    assert _dof_px(r.distance, 3.0, truth["focal_px"], truth["aperture"]) <= DOF_PX


def test_cylinder_radius_within_ten_percent():
    # 13 views: with 9 over a 1 m aperture, out-of-focus copies are 4 px apart and the radius is poorly determined.
    # With the detrended refit seed 0 gives +2.4 % and seed 3 +1.7 % (seed 3 gave 14 % with the plain fit alone).
    rec, truth = render(SceneSpec(kind="cylinder", distance=3.0, radius=0.8, aperture=1.0, images=13, seed=0))
    r = autofocus(rec, surface="cylinder", near=1.5, far=10.0)
    assert isinstance(r.surface, po.Cylinder)
    assert abs(float(r.surface.radius) - 0.8) <= RADIUS_REL * 0.8, float(r.surface.radius)
    assert _dof_px(r.distance, 3.0, truth["focal_px"], truth["aperture"]) <= DOF_PX


def test_world_plane_reports_view_axis_distance(plane_scene):
    rec, truth = plane_scene
    # The world frame is the centre camera's frame here, so the world plane Z = 4 is the target.
    r = autofocus(rec, surface="world-plane", near=1.0, far=20.0)
    assert r.surface.frame == "world"
    assert _dof_px(r.distance, 4.0, truth["focal_px"], truth["aperture"]) <= DOF_PX
    assert float(r.surface.offset) == pytest.approx(r.distance, rel=1e-4)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"roi": (80, 10, 30, 20)}, ValueError, "outside"),
        ({"roi": (-1, 0, 20, 20)}, ValueError, "outside"),
        ({"near": 0.0, "far": 5.0}, po.SurfaceError, "behind the camera"),
        ({"near": -1.0, "far": 5.0}, po.SurfaceError, "behind the camera"),
        ({"near": 5.0, "far": 4.0}, po.SurfaceError, "larger than near"),
        ({"surface": "cone"}, ValueError, "unknown surface kind"),
        ({"measure": "nope"}, ValueError, "unknown focus measure"),
        ({"rule": "middle"}, ValueError, "unknown peak rule"),
        ({"relative": True, "detrend_px": 0.0, "search": "sharpness"}, ValueError, "relative=True needs"),
        ({"relative": True, "surface": "tilted-plane", "search": "sharpness"}, ValueError, "relative=True needs"),
        ({"relative": True}, ValueError, "sharpness search"),
        ({"relative": "yes"}, ValueError, "relative must be True or False"),
        ({"shape_detrend": 1}, ValueError, "shape_detrend must be True or False"),
    ],
)
@pytest.mark.usefixtures("unchecked_annotations")  # deliberately mistyped arguments
def test_bad_arguments_raise_clear_errors(plane_scene, kwargs, error, match):
    with pytest.raises(error, match=match):
        autofocus(plane_scene[0], **kwargs)


def test_too_few_views_and_no_baseline(plane_scene):
    rec = plane_scene[0]
    with pytest.raises(ValueError, match="at least 2 views"):
        autofocus(rec.subset([0]))
    same = po.Recording(images=rec.images[:3], rotation=rec.rotation[:3], translation=np.zeros((3, 3)),
                        fx=rec.fx[:3], fy=rec.fy[:3], cx=rec.cx[:3], cy=rec.cy[:3])
    with pytest.raises(ValueError, match="baseline"):
        autofocus(same)


def test_find_peaks_ranks_by_prominence():
    curve = np.array([0.0, 1.0, 0.2, 0.3, 0.25, 3.0, 0.5, 0.6])
    peaks = find_peaks(curve)
    assert [i for i, _ in peaks] == [5, 1, 7, 3]
    # The highest peak stands 2.5 above the lower end of its right side; the first 0.8 above the dip at 0.2.
    assert [p for _, p in peaks] == pytest.approx([2.5, 0.8, 0.1, 0.05])


def test_cli_writes_json(plane_scene, tmp_path, capsys):
    from peeropt._cli.main import main

    rec_dir = tmp_path / "rec"
    po.save_recording(plane_scene[0], rec_dir)
    out = tmp_path / "af.json"
    img = tmp_path / "af.png"
    argv = ["autofocus", str(rec_dir), "--near", "1", "--far", "20", "--json", str(out), "--image", str(img)]
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    for key in ("distance", "surface", "score", "evaluations", "peaks", "sweep", "chosen_peak", "reason"):
        assert key in doc
    assert doc["surface"]["kind"] == "plane"
    assert len(doc["sweep"]["distances"]) == len(doc["sweep"]["scores"])
    assert _dof_px(doc["distance"], 4.0, plane_scene[1]["focal_px"], 0.3) <= DOF_PX
    assert img.is_file()
    assert doc["warnings"] == [] and "warning" not in capsys.readouterr().err
    # A doubtful result says so in the JSON and on stderr: the target at 4 m lies beyond a sweep ending at 2.5 m.
    short = ["autofocus", str(rec_dir), "--near", "1", "--far", "2.5", "--search", "sharpness", "--json",
             str(tmp_path / "short.json")]
    assert main(short) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "far end" in err
    assert json.loads((tmp_path / "short.json").read_text())["warnings"]
    # Refuses to overwrite without --force; with it, the next run (the relative score from the command line)
    # replaces the JSON. A bad combination is a clear error (exit code 2).
    assert main(argv) == 2
    assert main(argv + ["--force", "--search", "sharpness", "--measure", "teng", "--relative", "--detrend-px",
                        "3"]) == 0
    doc = json.loads(out.read_text())
    assert doc["relative"] is True and doc["detrend_px"] == 3.0
    assert _dof_px(doc["distance"], 4.0, plane_scene[1]["focal_px"], 0.3) <= DOF_PX
    assert main(argv + ["--force", "--relative", "--detrend-px", "0"]) == 2
    # --split: the layers search with the split-aperture detector, its layers named in the JSON
    assert main(argv + ["--force", "--split"]) == 0
    doc = json.loads(out.read_text())
    assert "split" in {lay["method"] for lay in doc["layers"]}
    assert _dof_px(doc["distance"], 4.0, plane_scene[1]["focal_px"], 0.3) <= DOF_PX


def test_accuracy_experiment_runs_on_tiny_config(tmp_path):
    from experiments.autofocus_accuracy import run
    from experiments.common import load_config

    summary = run(load_config("autofocus_tiny"), out_dir=tmp_path, progress=False)
    assert summary["plane_scenes"] == 2
    for suffix in (".png", ".json", ".csv"):
        assert (tmp_path / f"autofocus_tiny{suffix}").is_file()


def test_detrended_score_cancels_a_smooth_trend():
    # A target score even in u - u0 plus an occluder-like trend (linear + quadratic): the plain maximum moves,
    # the detrended one stays at u0.
    from peeropt._autofocus.scoring import detrend as _detrend

    u = np.linspace(0.0, 2.0, 2001)
    u0, delta = 0.8, 0.1
    target = lambda x: np.exp(-0.5 * ((x - u0) / 0.05) ** 2)  # noqa: E731
    trend = lambda x: 2.0 * x + 0.5 * x**2  # noqa: E731
    s = lambda x: target(x) + trend(x)  # noqa: E731
    assert abs(u[np.argmax(s(u))] - u0) > 0.005
    d = np.asarray(_detrend(s(u), s(u + delta), s(u - delta), np.ones_like(u, bool)))
    assert abs(u[np.argmax(d)] - u0) < 1e-3


def test_polish_at_full_resolution():
    # A downsampled evaluation (factor 2) is polished at full resolution on a centre crop.
    rec, _ = plane_recording(samples=VIEWS, aperture=0.3, distance=4.0, texture=random_texture(0, cell=0.05))
    f = float(rec.fx[0])
    r = autofocus(rec, near=1.0, far=20.0, downsample=2, polish_pixels=48 * 32, **SHARP)
    assert r.downsample == 2 and r.polish is not None
    assert r.polish["crop"][2] * r.polish["crop"][3] <= 48 * 32
    assert _dof_px(r.distance, 4.0, f, 0.3) <= DOF_PX
    assert abs(r.polish["shift_px"]) <= r.polish["window_px"] + 1e-6


def test_relative_detrended_score_is_scale_free():
    # S(u) / s(u): a gain on the score cancels, a plane sharper than its neighbours scores > 0, and a plain
    # score at or below 0 (a noise-corrected measure at its floor) scores -inf instead of dividing by it.
    from peeropt._autofocus.scoring import detrend as _detrend

    s0, s_near, s_far = np.array([2.0, 1.0, 0.0]), np.array([1.0, 2.0, 0.5]), np.array([1.0, 1.0, 0.5])
    ok = np.ones(3, bool)
    r = np.asarray(_detrend(s0, s_near, s_far, ok, relative=True))
    assert r[:2] == pytest.approx([0.5, -0.5]) and r[2] == -np.inf
    assert np.asarray(_detrend(10 * s0, 10 * s_near, 10 * s_far, ok, relative=True))[:2] == pytest.approx(r[:2])


def test_relative_score_recovers_a_plane(plane_scene):
    rec, truth = plane_scene
    r = autofocus(rec, near=1.0, far=20.0, measure="teng", relative=True, **SHARP)
    assert r.relative and "relative" in r.reason
    assert _dof_px(r.distance, 4.0, truth["focal_px"], truth["aperture"]) <= DOF_PX
    assert 0.0 < r.peaks[r.chosen_peak].score


def test_f0_world_plane_finds_the_forest_floor(f0_recording):
    # Needs ../shared/data/aos_f0 (the fixture skips with a reason where it is absent). The default F0 config
    # (relative detrended Tenengrad, 400 planes over 10-40 m) must pick the terrain near z = 0 (world z down),
    # not the crowns near z = -9 .. -13 where the plain score peaks; about 30 s on a 2-core CPU.
    from experiments.autofocus_f0 import _OPTIONS
    from experiments.common import load_config

    config = load_config("autofocus_f0")
    options = {k: config[k] for k in _OPTIONS if k in config}
    r = autofocus(f0_recording, int(config["view"]), surface="world-plane", **options)
    assert abs(float(r.surface.offset)) <= 1.5, (float(r.surface.offset), r.reason)
    plain_max_distance = r.sweep_distances[int(np.argmax(r.sweep_plain_scores))]
    assert plain_max_distance < r.distance - 8.0  # the canopy, metres nearer the cameras
    assert r.relative and "relative" in r.reason


# ------------------------------------------------------------------------------------ options and stages
# The stage tests reuse the 96 x 64, 9-view plane scene and the options of the tests above (near 1 m, far
# 20 m, 3 peaks), so they hit the kernels those tests compiled.

RANGE = {"near": 1.0, "far": 20.0, "search": "sharpness"}


def _same(a, b):
    """Two results' descriptions without the timings."""
    da, db = a.to_dict(), b.to_dict()
    da.pop("timings"), db.pop("timings")
    return json.dumps(da, sort_keys=True) == json.dumps(db, sort_keys=True)


@pytest.fixture(scope="module")
def plane_result(plane_scene):
    return autofocus(plane_scene[0], **RANGE)


@pytest.fixture(scope="module")
def plane_stages(plane_scene):
    """The stages of `autofocus(rec, near=1, far=20)` run one by one."""
    rec = plane_scene[0]
    opts = AutofocusOptions(**RANGE)
    view_index, view, roi = af_search.resolve_target(rec, None, None)
    prep = af_search.prepare(rec, view, view_index, roi, "plane", opts)
    delta = opts.detrend_px * prep.planes.du_px
    swept = sweep(prep.ev, prep.planes, prep.aux0, kind="plane", delta=delta, batch=opts.batch)
    fit, aux = af_search.refine(prep.ev, "plane", prep.planes, swept, prep.aux0, opts, prep.focal_px)
    return {"rec": rec, "opts": opts, "view": view, "prep": prep, "delta": delta, "swept": swept, "fit": fit,
            "aux": aux}


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"ratio": 1.5}, "ratio"),
        ({"peaks": 0}, "peaks"),
        ({"peaks": 2.5}, "peaks"),
        ({"step_px": 0.0}, "step_px"),
        ({"max_sweep": 1}, "max_sweep"),
        ({"batch": True}, "batch"),
        ({"min_coverage": -0.1}, "min_coverage"),
        ({"downsample": 0}, "downsample"),
        ({"max_tilt_deg": 90.0}, "max_tilt_deg"),
        ({"radius": -1.0}, "radius"),
        ({"tol": float("nan")}, "tol"),
        ({"detrend_px": float("inf")}, "detrend_px"),
        ({"polish": "yes"}, "polish"),
        ({"measure": "nope"}, "measure"),
        ({"rule": "middle"}, "rule"),
        ({"near": "far"}, "near"),
    ],
)
@pytest.mark.usefixtures("unchecked_annotations")  # deliberately mistyped arguments
def test_options_reject_bad_values_naming_the_option(kwargs, name):
    with pytest.raises(AutofocusError, match=name) as info:
        AutofocusOptions(**kwargs)
    assert isinstance(info.value, po.PeeroptError) and isinstance(info.value, ValueError)
    assert repr(kwargs[name]) in str(info.value) or str(kwargs[name]) in str(info.value)


@pytest.mark.usefixtures("unchecked_annotations")  # deliberately mistyped arguments
def test_options_are_frozen_checked_on_replace_and_sweep_range_errors():
    import dataclasses

    opts = AutofocusOptions(peaks=2.0, relative=np.bool_(False))
    assert opts.peaks == 2 and isinstance(opts.peaks, int) and opts.relative is False
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.peaks = 4
    with pytest.raises(AutofocusError, match="ratio"):
        dataclasses.replace(opts, ratio=-1.0)
    with pytest.raises(po.SurfaceError, match="near = -1.0"):
        AutofocusOptions(near=-1.0)
    with pytest.raises(po.SurfaceError, match="larger than near"):
        AutofocusOptions(near=5.0, far=4.0)
    with pytest.raises(AutofocusError, match="relative=True needs surface"):
        AutofocusOptions(relative=True, search="sharpness").check_for("cylinder")
    assert AutofocusOptions().measure_for("plane") == "tenv"
    assert AutofocusOptions().measure_for("cylinder") == "tenengrad"


def test_options_and_keywords_give_identical_results(plane_scene, plane_result):
    rec = plane_scene[0]
    assert _same(plane_result, autofocus(rec, options=AutofocusOptions(**RANGE)))
    # Keywords replace the options' values.
    assert _same(plane_result, autofocus(rec, options=AutofocusOptions(near=2.0, rule="best", search="sharpness"),
                                         near=1.0, far=20.0, rule="farthest"))
    with pytest.raises(TypeError, match="unknown option"):
        autofocus(rec, nearr=1.0)
    with pytest.raises(TypeError, match="AutofocusOptions"):
        autofocus(rec, options={"near": 1.0})


def test_warnings_flag_doubtful_results(plane_scene, plane_result):
    from peeropt._autofocus.layers import Layer

    rec, _ = plane_scene
    assert plane_result.warnings == ()  # the plane at 4 m, found inside a sweep of 1-20 m
    # The target at 4 m lies beyond a sweep that ends at 2.5 m: the score still rises at the far end.
    short = autofocus(rec, near=1.0, far=2.5, search="sharpness")
    assert any("far end" in w for w in short.warnings), short.warnings
    assert AutofocusResult.from_dict(json.loads(json.dumps(short.to_dict()))).warnings == short.warnings
    # Views of independent noise agree on no plane: the layers search finds no layer and falls back.
    rng = np.random.default_rng(0)
    noise = dataclasses.replace(rec, images=rng.integers(0, 256, np.shape(rec.images)).astype(rec.images.dtype))
    r = autofocus(noise, near=1.0, far=20.0)
    assert r.layers == () and any("no consistency layer" in w for w in r.warnings), (r.layers, r.warnings)
    # A chosen layer below WEAK_LAYER_SD is flagged, a stronger one is not.
    def layered(sd):
        lay = Layer(index=int(plane_result.peaks[plane_result.chosen_peak].index), distance=4.0, disparity_px=9.0,
                    vote=0.1, significance=sd, role="target")
        return dataclasses.replace(plane_result, search="layers", layers=(lay,))

    assert any("weak" in w for w in af_search.result_warnings(layered(af_search.WEAK_LAYER_SD - 0.5)))
    assert af_search.result_warnings(layered(af_search.WEAK_LAYER_SD + 0.5)) == ()


def test_check_roi_one_order_width_then_height():
    # 96 x 64 (W x H): x spans the width, y the height.
    assert check_roi((80, 48, 16, 16), 96, 64) == (80, 48, 16, 16)
    assert check_roi([0.0, 0, 96, 64], width=96, height=64) == (0, 0, 96, 64)
    with pytest.raises(AutofocusError, match="outside the image of 96 x 64"):
        check_roi((48, 56, 16, 16), 96, 64)
    with pytest.raises(AutofocusError, match="too small"):
        check_roi((0, 0, 4, 16), 96, 64, min_size=8)
    with pytest.raises(AutofocusError, match="empty"):
        check_roi((0, 0, 0, 16), 96, 64)
    with pytest.raises(AutofocusError, match="four integers"):
        check_roi((0, 0, float("nan"), 16), 96, 64)


def test_stage_sweep_range():
    f, a = 100.0, 0.3
    planes = sweep_range(1.0, 20.0, focal_px=f, aperture=a, view_width=96, step_px=1.0, max_sweep=96)
    du = np.diff(planes.u)
    assert np.allclose(du, du[0]) and du[0] < 0  # near to far, uniform in inverse distance
    assert planes.near == pytest.approx(1.0) and planes.far == pytest.approx(20.0)
    assert planes.step_u * f * a == pytest.approx(1.0, rel=0.05) and not planes.capped
    capped = sweep_range(1.0, 20.0, focal_px=f, aperture=a, view_width=96, step_px=1.0, max_sweep=10)
    assert len(capped.u) == 10 and capped.capped
    default = sweep_range(None, None, focal_px=f, aperture=a, view_width=96, step_px=1.0, max_sweep=96)
    assert default.far == pytest.approx(f * a) and default.near == pytest.approx(f * a / 48)
    with pytest.raises(po.SurfaceError, match="larger than near"):
        sweep_range(None, 0.1, focal_px=f, aperture=a, view_width=96, step_px=1.0, max_sweep=96)


def test_stage_extend_and_detrend_sweep():
    u = np.linspace(2.0, 0.05, 40)  # near to far
    step = abs(u[1] - u[0])
    u_all, n_near = extend_sweep(u, step, 2.5 * step)
    assert n_near == 3 and np.allclose(np.diff(u_all), -step) and (u_all > 0).all()
    assert np.array_equal(u_all[n_near:n_near + len(u)], u)
    u0 = u[17]
    target = np.exp(-0.5 * ((u_all - u0) / (3 * step)) ** 2)
    scores = target + 3.0 * u_all  # a target plus a trend towards the camera
    plain, detrended = detrend_sweep(u, u_all, scores, n_near, 2 * step)
    assert np.array_equal(plain, scores[n_near:n_near + len(u)])
    assert np.argmax(detrended) == 17
    plain0, score0 = detrend_sweep(u, u_all, scores, n_near, 0.0)  # no offset: the plain score
    assert score0 is plain0 and np.array_equal(plain0, plain)
    _, rel = detrend_sweep(u, u_all, scores - 3.0, n_near, 2 * step, relative=True)
    assert np.isneginf(rel[scores[n_near:n_near + len(u)] - 3.0 <= 0]).all()


def test_stage_peaks_starts_brackets_and_choice():
    scores = np.array([-np.inf, 0.5, 1.0, 0.2, 0.3, 0.25, 3.0, 0.5])  # -inf counts as the lowest, 0.2
    starts = af_peaks.peak_starts(scores, 5)
    assert [i for i, _ in starts] == [6, 2, 4, 6, 2]  # three peaks, repeated to fill five starts
    lo, hi = af_peaks.peak_brackets(np.linspace(3.0, 1.0, 8), np.array([0, 6, 7]))
    assert lo == pytest.approx([2 + 5 / 7, 1.0, 1.0]) and hi == pytest.approx([3.0, 1 + 4 / 7, 1 + 2 / 7])
    d, s = np.array([2.0, 4.0, 6.0]), np.array([1.0, 0.5, 0.2])
    assert af_peaks.choose_peak(d, s, "farthest", 0.3)[0] == 1
    assert af_peaks.choose_peak(d, s, "farthest", 0.1)[0] == 2
    assert af_peaks.choose_peak(d, s, "best", 0.1)[0] == 0
    assert af_peaks.choose_peak(d, np.array([0.5, 1.0, 0.2]), "nearest", 0.3)[0] == 0


def test_stage_prepare(plane_stages):
    prep = plane_stages["prep"]
    assert prep.downsample == 1 and prep.ev.view.intrinsics.width == 96 and prep.ev.view.intrinsics.height == 64
    # The scene is a noiseless piecewise-constant render: its noise estimate is 0 where sampling the view is
    # exact (a GPU) and rounding-small elsewhere; finite and non-negative either way.
    assert prep.ev.measure == "tenv" and np.isfinite(prep.view_noise) and 0 <= prep.view_noise < 1e-3
    assert prep.aperture == pytest.approx(0.3, rel=1e-3)
    assert prep.planes.near == pytest.approx(1.0) and prep.planes.far == pytest.approx(20.0)
    assert set(prep.aux0) == {"ray", "g", "cz"}


def test_stage_sweep(plane_stages, plane_scene, plane_result):
    prep, swept = plane_stages["prep"], plane_stages["swept"]
    assert swept.evaluations % 8 == 0 and swept.evaluations >= len(prep.planes.u)
    assert np.array_equal(swept.scores, plane_result.sweep_scores)
    assert np.array_equal(swept.plain, plane_result.sweep_plain_scores)
    truth = plane_scene[1]
    best = 1.0 / prep.planes.u[int(np.argmax(swept.scores))]
    assert _dof_px(best, 4.0, truth["focal_px"], truth["aperture"]) <= 1.5  # within a sweep step and the DOF
    # A batch is padded to its fixed shape: 5 planes cost one batch of 8.
    part, n = score_planes(prep.ev, prep.planes.u[:5], prep.aux0, kind="plane", batch=8)
    assert n == 8 and part.shape == (5,)


def test_stage_refine_and_peaks(plane_stages, plane_scene, plane_result):
    fit, aux, prep, swept = plane_stages["fit"], plane_stages["aux"], plane_stages["prep"], plane_stages["swept"]
    assert fit.ys.shape == (3,) and fit.converged.dtype == bool and fit.detrended
    peaks, sources = build_peaks("plane", prep.planes.u, swept.scores, fit, aux, plane_stages["view"])
    assert [p.distance for p in peaks] == sorted(p.distance for p in peaks)
    assert [p.to_dict() for p in peaks] == [p.to_dict() for p in plane_result.peaks]
    best = peaks[int(np.argmax([p.score for p in peaks]))]
    truth = plane_scene[1]
    assert best.converged and _dof_px(best.distance, 4.0, truth["focal_px"], truth["aperture"]) <= DOF_PX
    assert fit.evaluations == 3 * 3 * (1 + int(fit.steps.max()) + 1)  # 3 starts, 3 integrals per evaluation


def test_stage_polish(plane_stages):
    # The window: 2 full-resolution pixels (at least half a step), enough steps for 0.05 px.
    half, n = polish_window(2.0, 0.01, 0.001)
    assert half == pytest.approx(0.02) and 0.618**n * 2 * half <= 0.05 * 0.01 < 0.618 ** (n - 1) * 2 * half
    assert polish_window(2.0, 0.01, 0.1)[0] == pytest.approx(0.05)
    # At full resolution with the whole view inside the crop, there is nothing to polish.
    st = plane_stages
    fit = st["fit"]
    args = (st["rec"], st["view"], None, None, st["prep"].ev.view, fit.ys[0], fit.brackets[0], st["aux"])
    kw = dict(kind="plane", measure="tenv", detrended=True, focal_px=st["prep"].focal_px,
              aperture=st["prep"].aperture, step_u=st["prep"].planes.step_u, distance_before=1.0)
    assert polish_peak(*args, options=st["opts"], **kw) is None
    assert polish_peak(*args, options=AutofocusOptions(polish=False), **kw) is None


def test_result_round_trip(plane_result):
    d = plane_result.to_dict()
    assert result_to_dict(plane_result) == d
    back = AutofocusResult.from_dict(json.loads(json.dumps(d)))
    assert back.to_dict() == d
    assert isinstance(back.surface, po.Plane) and back.distance == plane_result.distance
    assert np.array_equal(back.sweep_scores, plane_result.sweep_scores)
    assert np.array_equal(back.sweep_plain_scores, plane_result.sweep_plain_scores)
    p = plane_result.peaks[0]
    assert Peak.from_dict(json.loads(json.dumps(p.to_dict()))).to_dict() == p.to_dict()
    # Non-finite values written as null (as the command line does) read back as -inf / NaN.
    d_null = dict(d, distance=None, sweep=dict(d["sweep"], scores=[None] + d["sweep"]["scores"][1:]))
    back = AutofocusResult.from_dict(d_null)
    assert math.isnan(back.distance) and back.sweep_scores[0] == -np.inf
