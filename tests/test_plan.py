"""Planning: reachable poses, never worse than the starting pattern, timing, motion files, adaptive mode, CLI."""

import json
import re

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
    import jax

    from peeropt._cli.compile_cache import enable_compile_cache
    from peeropt._cli.main import main

    monkeypatch.setenv("PEEROPT_COMPILE_CACHE", "off")
    suite_cache = jax.config.jax_compilation_cache_dir  # the suite's own (tests/conftest.py)
    assert enable_compile_cache() == suite_cache  # a cache JAX already has is kept
    jax.config.update("jax_compilation_cache_dir", "")
    try:
        assert enable_compile_cache() is None  # none configured and "off": none enabled
        assert jax.config.jax_compilation_cache_dir == ""
    finally:
        jax.config.update("jax_compilation_cache_dir", suite_cache)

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


# ------------------------------------------------------------------------------------------ options


@pytest.mark.parametrize("name, bad", [
    ("samples", 0), ("samples", 2.5), ("samples", True), ("duration", 0.0), ("duration", -1.0),
    ("objective", "sharpness"), ("spread_weight", -0.1), ("grid", (32,)), ("grid", (0, 24)), ("width", 1),
    ("focal_distance", 0.0), ("occluder_distance", -1.0), ("refine", "yes"), ("refine_steps", 0), ("blur", 0.0),
    ("crop", 0.0), ("crop", 1.5), ("mean_floor", "best"), ("mean_floor", 1.5), ("min_separation", -0.01),
    ("progress", 1),
])
@pytest.mark.usefixtures("unchecked_annotations")  # deliberately mistyped arguments
def test_plan_options_name_the_bad_option(name, bad):
    with pytest.raises(_plan.PlanError, match=rf"PlanOptions\.{name} must be .*got {re.escape(repr(bad))}"):
        _plan.PlanOptions(**{name: bad})
    with pytest.raises(_plan.PlanError, match=rf"PlanOptions\.{name}"):  # the keywords of plan() alike
        _plan.plan(_scene(), REACH, **{name: bad})


@pytest.mark.usefixtures("unchecked_annotations")  # deliberately mistyped arguments
def test_plan_options_defaults_are_frozen_and_normalised():
    import dataclasses

    o = _plan.PlanOptions()
    assert (o.samples, o.objective, o.grid, o.width, o.refine_steps, o.mean_floor, o.min_separation) == (
        30, "coverage", (64, 48), 160, 40, "start", "auto")
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.samples = 3
    p = _plan.PlanOptions(samples=12.0, grid=[32, 24])
    assert p.samples == 12 and isinstance(p.samples, int) and p.grid == (32, 24)
    assert issubclass(_plan.PlanError, __import__("peeropt").PeeroptError)
    with pytest.raises(TypeError, match="sample"):
        _plan.plan(_scene(), REACH, sample=12)


def test_options_and_keywords_give_the_same_plan():
    kw = dict(samples=8, refine=False, **KW)
    a = _plan.plan(_scene(), REACH, **kw)
    b = _plan.plan(_scene(), REACH, options=_plan.PlanOptions(**kw))
    c = _plan.plan(_scene(), REACH, options=_plan.PlanOptions(samples=3, **KW), samples=8, refine=False)
    for other in (b, c):
        np.testing.assert_array_equal(a.params, other.params)
        assert a.predicted == other.predicted and a.references == other.references and a.stages == other.stages


# ------------------------------------------------------------------------------------------ stages

P = 24


def _fake_task():
    """A task without a scene: P points along camera x; a view misses the points within 2 cm of its own x."""
    import types

    import jax.numpy as jnp

    u = np.linspace(-0.12, 0.12, P)

    def visibility(q):
        x = np.asarray(q, np.float64)[:, :1]
        return jnp.asarray(np.abs(x - u[None]) > 0.02), jnp.ones((x.shape[0], P), bool)

    zero = jnp.zeros(P, jnp.float32)
    return _plan.VisibilityTask(types.SimpleNamespace(weight=jnp.ones(P, jnp.float32)), None, visibility, None,
                                zero, zero, 0, "fake")


def test_stages_alone():
    reach = _plan.reach_model(REACH)
    task = _fake_task()
    opt = _plan.PlanOptions(samples=6)
    refs = _plan.reference_stage(task, reach, opt)
    assert list(refs.measures) == list(_plan.REFERENCE_MOTIONS) and refs.start in _plan.REFERENCE_MOTIONS
    assert refs.V.shape == (3 * 6, P) and refs.floor == pytest.approx(refs.measures[refs.start]["mean_visibility"])
    assert _plan.reference_stage(task, reach, _plan.PlanOptions(samples=6, mean_floor=None)).floor == -np.inf
    cands = _plan.candidate_stage(task, reach, refs)
    c = reach.candidates.shape[0] + 18
    assert cands.params.shape == (c, 3) and cands.V.shape == (c, P)
    np.testing.assert_array_equal(cands.params[-6:], refs.params["diagonal"])
    sel = _plan.selection_inputs(cands, reach, opt)
    assert sel.V.shape[0] % _plan.CANDIDATE_BLOCK == 0 and int(sel.valid.sum()) == c and sel.separation > 0
    near = np.asarray(sel.near)
    assert (near == near.T).all() and near[np.arange(c), np.arange(c)].all() and not near[c:].any()
    idx = np.asarray(_plan.initial_pattern(task, sel, opt, 6))
    assert len(set(idx.tolist())) == 6 and np.asarray(sel.valid)[idx].all()
    better = np.asarray(_plan.exchange_pass(task, sel, idx, refs.floor))
    assert task.score(cands.params[better], opt, refs.floor)["objective_value"] >= task.score(
        cands.params[idx], opt, refs.floor)["objective_value"] - 1e-6
    assert _plan.refinement(cands.params[idx], task, reach, opt, refs.floor) is None  # no field: no refinement
    q = _plan._chosen(cands.params, idx[:4], 6)
    np.testing.assert_array_equal(q[4:], q[:2])
    first = ("a", q, {"objective_value": 1.0})
    assert _plan.keep_best([first, ("b", q, {"objective_value": 1.0}), ("c", q, {"objective_value": 0.5})]) is first


def test_path_timing_stage():
    reach = _plan.reach_model(REACH)
    q = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.04, 0.1]])
    ordered, times, least, duration = _plan.path_timing(q, reach, None)
    assert sorted(map(tuple, ordered)) == sorted(map(tuple, q)) and tuple(ordered[0]) == (0.0, 0.0, 0.0)
    assert times[0] == 0 and np.all(np.diff(times) > 0) and duration == least == pytest.approx(times[-1])
    _, slow, _, d2 = _plan.path_timing(q, reach, 3 * least)
    np.testing.assert_allclose(slow, 3 * times)
    assert d2 == 3 * least
    with pytest.raises(_plan.PlanError, match="too short"):
        _plan.path_timing(q, reach, 0.5 * least)
    checked = _plan.robot_check(_plan._motion_of(ordered, times, reach.pivot), ordered, reach)
    assert checked["joints"] is None and checked["feasible"].all()


def test_rest_to_rest_time_is_one_function_for_numbers_and_arrays():
    from peeropt._robot.model import rest_to_rest_time

    v, a = 0.3, 1.0
    assert rest_to_rest_time(0.0, v, a) == 0.0 and rest_to_rest_time(-1.0, v, a) == 0.0
    assert rest_to_rest_time(0.04, v, a) == pytest.approx(2 * np.sqrt(0.04 / a))  # never reaches v
    assert rest_to_rest_time(1.0, v, a) == pytest.approx(1.0 / v + v / a)  # cruises
    d = np.array([0.0, 0.04, v**2 / a, 1.0])
    np.testing.assert_allclose(rest_to_rest_time(d, v, a), [rest_to_rest_time(x, v, a) for x in d])
    assert isinstance(rest_to_rest_time(0.5, v, a), float)


def test_largest_feasible_search():
    from peeropt._robot.reach import largest_feasible

    limit = {"a": 0.37, "b": 0.05, "c": 2.0}
    found = largest_feasible(lambda k, r: np.array([[k, r]], object), lambda rows: np.array(
        [r <= limit[k] for k, r in rows]), {"a": 1.0, "b": 1.0, "c": 1.0}, steps=10)
    for k in ("a", "b"):
        assert limit[k] - 1.0 / 100 <= found[k] <= limit[k]
    assert found["c"] == pytest.approx(1.1)  # all feasible: up to one fine step past the bound


# ------------------------------------------------------------------------------------------ serialisation


def test_plan_round_trips_through_dict_and_file(plan_coverage, tmp_path):
    p = plan_coverage
    q = _plan.Plan.from_dict(p.to_dict())
    assert q.to_dict() == _plan.Plan.from_dict(q.to_dict()).to_dict()
    np.testing.assert_allclose(np.asarray(q.motion.T_start_camera.rotation),
                               np.asarray(p.motion.T_start_camera.rotation), atol=1e-6)
    np.testing.assert_allclose(np.asarray(q.motion.times), np.asarray(p.motion.times), atol=1e-4)
    np.testing.assert_allclose(q.params, p.params, atol=1e-6)
    assert (q.predicted, q.references, q.start, q.stages) == (p.predicted, p.references, p.start, p.stages)
    assert (q.duration, q.samples, q.source, q.joints, q.T_world_camera) == (p.duration, 12, p.source, None, None)
    loaded = _plan.load_plan(_plan.write_plan(p, tmp_path / "plan.json"))
    assert loaded.to_dict() == q.to_dict()
    with pytest.raises(_plan.PlanError, match="poses"):
        _plan.Plan.from_dict({k: v for k, v in p.to_dict().items() if k != "poses"})


def test_planar_reach_round_trips_and_reads_reach_descriptions(tmp_path):
    r = _plan.PlanarReach(REACH.boundary, max_pan=0.2, pivot_distance=0.35, max_linear_speed=0.4)
    back = _plan.PlanarReach.from_dict(json.loads(json.dumps(r.to_dict())))
    np.testing.assert_array_equal(back.boundary, r.boundary)
    assert (back.max_pan, back.pivot_distance, back.max_linear_speed, back.max_angular_accel) == (0.2, 0.35, 0.4, 2.0)
    path = tmp_path / "reach.json"
    path.write_text(json.dumps(r.to_dict()))
    assert _plan.PlanarReach.from_description(path).max_linear_speed == 0.4
    assert _plan.reach_model(r).limits[0] == 0.4 and _plan.reach_model(REACH).limits[0] == 0.3
    for bad in ({}, {"motion_plane": {"boundary": [[0, 0], [1, 0]]}}):
        with pytest.raises(_plan.PlanError, match="reach description|boundary"):
            _plan.PlanarReach.from_dict(bad)
    # A description as `peeropt reach` writes it: the pan range under axis_limits (the narrower side counts).
    described = {"motion_plane": {"axes": ["x", "y"], "boundary": REACH.boundary.tolist()},
                 "axis_limits": {"z": [-0.1, 0.1], "tilt": [-0.3, 0.3], "pan": [-0.14, 0.17], "roll": [-0.2, 0.2]}}
    assert _plan.PlanarReach.from_dict(described).max_pan == pytest.approx(0.14)


def test_plan_figure_is_drawn_atomically(plan_coverage, tmp_path):
    from peeropt._plots import plan_figure

    path = plan_figure(plan_coverage, tmp_path / "plan.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(FileExistsError, match="force"):
        plan_figure(plan_coverage, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.png"]
