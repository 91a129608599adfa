"""Planning: reachable poses, never worse than the starting pattern, timing, motion files, adaptive mode, CLI."""

import json

import numpy as np
import pytest

from peeropt._planning import plan as _plan
from peeropt._robot.reach import inside_boundary
from peeropt._scenes import model as sc
from peeropt._scenes.render import load_motion_file, simulate

A = np.linspace(0, 2 * np.pi, 48, endpoint=False)
# About the anymal_like motion-plane reach (a polygon, so these tests need no MJX compilation).
REACH = _plan.PlanarReach(np.stack([0.138 * np.cos(A), 0.10 * np.sin(A)], 1), max_pan=np.radians(20))
KW = dict(grid=(32, 24), width=64)


def _scene(**kw):
    fol = sc.Foliage(density=0.6, near_m=1.2, far_m=2.0, layers=2, leaf_length_m=0.08)
    return sc.Scene(name="t", seed=4, camera=sc.CameraSpec(50.0, 64, 48), target=sc.Target(distance_m=4.0),
                    foliage=fol, **kw)


@pytest.fixture(scope="module")
def plan_coverage():
    return _plan.plan(_scene(), REACH, samples=12, **KW)


def test_every_planned_pose_is_reachable(plan_coverage):
    p = plan_coverage
    assert p.samples == 12 and p.feasible.all()
    centres = np.asarray(p.motion.T_start_camera.translation)[:, :2]
    assert inside_boundary(REACH.boundary, centres).all()
    assert np.all(np.abs(p.params[:, 2]) <= REACH.max_pan + 1e-9)


def test_never_worse_than_the_starting_pattern(plan_coverage):
    p = plan_coverage
    assert p.predicted["objective_value"] >= p.start["objective_value"] - 1e-9
    assert p.start["name"] in _plan.REFERENCE_MOTIONS
    best_ref = max(v["seen_fraction"] for v in p.references.values())
    assert p.predicted["seen_fraction"] >= best_ref - 1e-9
    # Refinement off, and the contrast objective: the same guarantee.
    for kw in ({"refine": False}, {"objective": "contrast"}):
        q = _plan.plan(_scene(), REACH, samples=12, **{**KW, **kw})
        assert q.predicted["objective_value"] >= q.start["objective_value"] - 1e-9


def test_mean_floor_keeps_the_start_visibility(plan_coverage):
    # Default floor: the starting pattern's mean visibility; the plan still covers at least as much as it.
    p = plan_coverage
    assert p.stages["mean_floor"] == pytest.approx(p.start["mean_visibility"])
    assert p.predicted["mean_visibility"] >= p.start["mean_visibility"] - 1e-6
    assert p.predicted["seen_fraction"] >= p.start["seen_fraction"] - 1e-9
    free = _plan.plan(_scene(), REACH, samples=12, mean_floor=None, refine=False, **KW)
    assert free.stages["mean_floor"] is None
    strict = _plan.plan(_scene(), REACH, samples=12, mean_floor="references", refine=False, **KW)
    top = max(r["mean_visibility"] for r in strict.references.values())
    assert strict.stages["mean_floor"] == pytest.approx(top)
    assert strict.predicted["mean_visibility"] >= top - 1e-6
    for bad in ("best", -0.1, 1.5, True):
        with pytest.raises(_plan.PlanError, match="mean_floor"):
            _plan.plan(_scene(), REACH, samples=12, mean_floor=bad, **KW)


def test_min_separation_spreads_the_views():
    p = _plan.plan(_scene(), REACH, samples=12, refine=False, **KW)
    sep = p.stages["min_separation_m"]
    assert sep > 0
    c = np.asarray(p.motion.T_start_camera.translation)
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)[np.triu_indices(12, 1)]
    assert d.min() >= sep * (1 - 1e-5)  # the reach has room for 12 views this far apart
    assert _plan.plan(_scene(), REACH, samples=12, refine=False, min_separation=None, **KW).stages[
        "min_separation_m"] == 0.0
    with pytest.raises(_plan.PlanError, match="min_separation"):
        _plan.plan(_scene(), REACH, samples=12, min_separation=-0.01, **KW)


def test_exchange_never_lowers_the_objective():
    import jax.numpy as jnp

    rng = np.random.default_rng(3)
    c, p, n = 40, 64, 6
    V = rng.random((c, p)) < 0.3
    F = V | (rng.random((c, p)) < 0.8)
    w = (rng.random(p) < 0.9).astype(np.float32)
    zero = jnp.zeros(p, jnp.float32)
    valid = np.arange(c) < c - 5  # the last five are padding
    idx0 = jnp.asarray(rng.choice(c - 5, n, replace=False), jnp.int32)
    for floor in (-1.0, 0.5):
        idx = np.asarray(_plan.exchange_improve(jnp.asarray(V), jnp.asarray(F), jnp.asarray(w), zero, zero, idx0,
                                                jnp.asarray(valid), jnp.float32(floor)))
        assert len(set(idx.tolist())) == n and valid[idx].all()
        value = lambda i, floor=floor: float(_plan._score(V[i], F[i], jnp.asarray(w), zero, zero, "coverage", 1.0,
                                                          floor)["objective_value"])
        assert value(idx) >= value(np.asarray(idx0)) - 1e-6


def test_path_timing_and_limits(plan_coverage):
    p = plan_coverage
    t = np.asarray(p.motion.times)
    assert t[0] == 0 and np.all(np.diff(t) > 0) and t[-1] == pytest.approx(p.duration, rel=1e-5)
    assert p.duration == pytest.approx(p.min_duration)
    with pytest.raises(_plan.PlanError, match="too short"):
        _plan.plan(_scene(), REACH, samples=12, duration=0.01, **KW)
    slow = _plan.plan(_scene(), REACH, samples=12, duration=2 * p.min_duration, refine=False, **KW)
    assert slow.duration == pytest.approx(2 * slow.min_duration)


def test_order_path_is_no_longer_than_given_order():
    rng = np.random.default_rng(0)
    q = np.concatenate([rng.uniform(-0.1, 0.1, (15, 2)), np.zeros((15, 1))], 1)
    lim = (0.3, 1.0, 0.6, 2.0)
    total = lambda o: sum(_plan._pair_times(q[o][i : i + 2], 0.4, lim)[0, 1] for i in range(14))
    order = _plan.order_path(q, 0.4, lim)
    assert sorted(order) == list(range(15))
    assert total(order) <= total(np.arange(15)) + 1e-12


def test_plan_json_is_a_motion_file(plan_coverage, tmp_path):
    path = _plan.write_plan(plan_coverage, tmp_path / "plan.json")
    doc = json.loads(path.read_text())
    for entry in [doc, *doc["references"].values()]:
        assert 0 <= entry["seen_fraction"] <= 1 and 0 <= entry["mean_visibility"] <= 1
    m = load_motion_file(path)
    np.testing.assert_allclose(np.asarray(m.T_start_camera.translation),
                               np.asarray(plan_coverage.motion.T_start_camera.translation), atol=1e-6)
    with pytest.raises(Exception, match="exists"):
        _plan.write_plan(plan_coverage, path)


def test_adaptive_plan_adds_views_where_the_scan_left_gaps():
    scene = _scene()
    rec, truth = simulate(scene, "horizontal", samples=5, aperture=0.2, with_masks=True)
    p = _plan.plan(rec, REACH, samples=6, focal_distance=4.0, occluder_distance=1.6, **KW)
    assert p.prior_views == 5
    first = p.references["horizontal"]  # the scan's own coverage is part of every candidate's prior
    assert p.predicted["seen_fraction"] >= first["seen_fraction"] - 1e-9
    assert p.predicted["seen_fraction"] > 0.9


def test_cli_plan(tmp_path, monkeypatch):
    from peeropt._cli.main import main
    from peeropt._cli.plan import enable_compile_cache

    monkeypatch.setenv("PEEROPT_COMPILE_CACHE", "off")  # the test session's compilations stay off the disk
    assert enable_compile_cache() is None

    reach = tmp_path / "reach.json"
    reach.write_text(json.dumps({"motion_plane": {"boundary": REACH.boundary.tolist()},
                                 "axes": {"pan": [-float(np.radians(20)), float(np.radians(20))]}}))
    scene = tmp_path / "scene.toml"
    scene.write_text('name = "c"\nseed = 4\n[camera]\nwidth = 64\nheight = 48\n[target]\ndistance_m = 4.0\n'
                     '[foliage]\ndensity = 0.6\nnear_m = 1.2\nfar_m = 2.0\nlayers = 2\nleaf_length_m = 0.08\n')
    out, fig = tmp_path / "plan.json", tmp_path / "plan.png"
    argv = ["plan", str(scene), "--robot", str(reach), "--samples", "12", "--out", str(out), "--figure", str(fig),
            "--grid", "32", "24", "--width", "64"]
    assert main(argv) == 0
    assert json.loads(out.read_text())["samples"] == 12 and fig.stat().st_size > 0
    assert main(argv) == 2  # no overwrite without --force
    assert main(argv + ["--force", "--no-refine", "--mean-floor", "none"]) == 0
    assert json.loads(out.read_text())["stages"]["mean_floor"] is None
    assert main(argv + ["--force", "--mean-floor", "2"]) == 2  # argparse's refusal


def test_integral_of_a_scattered_motion_is_registered_to_the_reference():
    # compare_motions scores a plan's integral against the centre camera's clean reference: it must be made
    # from that camera, wherever the plan's middle view lies (a clear scene integrates back to the reference).
    from peeropt._planning.compare import integral_quality

    q = np.array([[0.1, 0.08, 0.2], [-0.1, 0.05, -0.1], [0.05, -0.08, 0.0]])
    T = _plan.poses_from_params(q, REACH.pivot_distance)
    m = _plan.Motion("scattered", np.arange(3.0), T, np.asarray(T.translation)[:, :2])
    rec, truth = simulate(_scene().replace(foliage=None), m, size=(64, 48))
    assert integral_quality(rec, truth)[2] > 0.9
