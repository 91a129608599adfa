"""Autofocus recovers the surfaces it was given: planes, occluded planes, tilted planes, cylinders.

All recordings are 96 x 64 pixels with 9 views, so the sweep and each refinement compile once.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import peeropt as po
from peeropt._autofocus.search import autofocus, find_peaks
from peeropt._scenes.synthetic import bars_occluder, plane_recording, random_texture

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_scenes import SceneSpec, render  # noqa: E402

VIEWS = 9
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
    r = autofocus(rec, near=1.0, far=20.0)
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
    rec, _ = plane_recording(samples=VIEWS, aperture=0.3, distance=4.0, texture=random_texture(0, 0.1),
                             occluder=(2.0, bars_occluder(0.03, 0.1), 0.2))
    r = autofocus(rec, near=1.0, far=20.0)
    near_ok = [p for p in r.peaks if _dof_px(p.distance, 2.0, f, 0.3) <= DOF_PX]
    far_ok = [p for p in r.peaks if _dof_px(p.distance, 4.0, f, 0.3) <= DOF_PX]
    assert near_ok and far_ok, [(p.distance, p.score) for p in r.peaks]
    assert _dof_px(r.distance, 4.0, f, 0.3) <= DOF_PX
    assert "farthest" in r.reason
    # The other rule takes the occluder when it scores best.
    best = max(r.peaks, key=lambda p: p.score)
    r_best = autofocus(rec, near=1.0, far=20.0, rule="best")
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
        ({"relative": True, "detrend_px": 0.0}, ValueError, "relative=True needs"),
        ({"relative": True, "surface": "tilted-plane"}, ValueError, "relative=True needs"),
        ({"relative": "yes"}, ValueError, "relative must be True or False"),
        ({"shape_detrend": 1}, ValueError, "shape_detrend must be True or False"),
    ],
)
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


def test_cli_writes_json(plane_scene, tmp_path):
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
    # Refuses to overwrite without --force.
    assert main(argv) == 2
    assert main(argv + ["--force"]) == 0
    # The relative score from the command line; a bad combination is a clear error (exit code 2).
    assert main(argv + ["--force", "--measure", "teng", "--relative", "--detrend-px", "3"]) == 0
    doc = json.loads(out.read_text())
    assert doc["relative"] is True and doc["detrend_px"] == 3.0
    assert _dof_px(doc["distance"], 4.0, plane_scene[1]["focal_px"], 0.3) <= DOF_PX
    assert main(argv + ["--force", "--relative", "--detrend-px", "0"]) == 2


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
    from peeropt._autofocus.search import _detrend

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
    rec, _ = plane_recording(samples=VIEWS, aperture=0.3, distance=4.0, texture=random_texture(0, 0.05))
    f = float(rec.fx[0])
    r = autofocus(rec, near=1.0, far=20.0, downsample=2, polish_pixels=48 * 32)
    assert r.downsample == 2 and r.polish is not None
    assert r.polish["crop"][2] * r.polish["crop"][3] <= 48 * 32
    assert _dof_px(r.distance, 4.0, f, 0.3) <= DOF_PX
    assert abs(r.polish["shift_px"]) <= r.polish["window_px"] + 1e-6


def test_relative_detrended_score_is_scale_free():
    # S(u) / s(u): a gain on the score cancels, a plane sharper than its neighbours scores > 0, and a plain
    # score at or below 0 (a noise-corrected measure at its floor) scores -inf instead of dividing by it.
    from peeropt._autofocus.search import _detrend

    s0, s_near, s_far = np.array([2.0, 1.0, 0.0]), np.array([1.0, 2.0, 0.5]), np.array([1.0, 1.0, 0.5])
    ok = np.ones(3, bool)
    r = np.asarray(_detrend(s0, s_near, s_far, ok, relative=True))
    assert r[:2] == pytest.approx([0.5, -0.5]) and r[2] == -np.inf
    assert np.asarray(_detrend(10 * s0, 10 * s_near, 10 * s_far, ok, relative=True))[:2] == pytest.approx(r[:2])


def test_relative_score_recovers_a_plane(plane_scene):
    rec, truth = plane_scene
    r = autofocus(rec, near=1.0, far=20.0, measure="teng", relative=True)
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
