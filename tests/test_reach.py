"""Reach: boundary in the camera's motion plane, axis limits, reference apertures, JSON, figure and CLI."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

from peeropt._cli.reach import register  # noqa: E402
from peeropt._errors import OutputExistsError  # noqa: E402
from peeropt._plots import reach_figure  # noqa: E402
from peeropt._robot.model import load_robot  # noqa: E402
from peeropt._robot.reach import describe_reach, inside_boundary, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ANYMAL = ROOT / "configs/robots/anymal_like.toml"


@pytest.fixture(scope="module")
def robot():
    return load_robot(ANYMAL)


@pytest.fixture(scope="module")
def description(robot):
    return describe_reach(robot, samples=512, rays=16)


def test_extents_match_the_reference_robot(description):
    # The reference quadruped swayed its base about 30 cm sideways and 20 cm up and down.
    refs = description["reference_motions"]
    assert 0.25 <= refs["horizontal"]["max_aperture"] <= 0.36
    mp = description["motion_plane"]
    assert 0.15 <= mp["extent_y"] <= 0.25
    assert 0.25 <= mp["extent_x"] <= 0.40
    # Horizontal reach is symmetric (a left-right symmetric robot); vertical is not (legs extend less).
    assert mp["x_range"][0] == pytest.approx(-mp["x_range"][1], abs=2e-3)
    assert 0.1 <= refs["vertical"]["max_aperture"] <= mp["extent_y"] + 1e-6
    assert 0.0 < refs["rotation"]["max_aperture"] <= 2 * refs["rotation"]["pivot_distance"]
    assert refs["horizontal"]["min_duration_at_90pct"] > 0


def test_boundary_contains_the_reference_motions(robot, description):
    from peeropt._robot.reach import motion_offsets

    b = np.asarray(description["motion_plane"]["boundary"])
    assert inside_boundary(b, [[0.0, 0.0]])[0]
    assert not inside_boundary(b, [[0.6, 0.0]])[0]
    for name in ("horizontal", "vertical", "diagonal"):
        a = 0.9 * description["reference_motions"][name]["max_aperture"]
        off = motion_offsets(name, a, 9, 0.4)
        assert np.all(inside_boundary(b * 1.001, off[:, :2])), name
        plan = robot.check_motion(__import__("peeropt._geometry.motions", fromlist=["x"]).motion_by_name(name, a, 9))
        assert plan.all_feasible, (name, plan.reasons)


def test_axis_limits_and_samples(description):
    ax = description["axis_limits"]
    for name, (lo, hi) in ax.items():
        assert lo < 0 < hi, name
    assert 0.02 < ax["pan"][1] < 0.8  # radians of base yaw with the feet planted
    s = description["samples"]
    assert s["count"] == 512 and 0 < s["feasible"] < 512
    assert sum(s["infeasible_by_reason"].values()) >= s["count"] - s["feasible"]
    assert len(s["feasible_camera_offsets"]) == s["feasible"]


def test_json_and_figure_written_atomically(robot, description, tmp_path):
    out = tmp_path / "reach.json"
    write_json(out, description)
    assert json.loads(out.read_text())["robot"] == "anymal_like"
    with pytest.raises(FileExistsError, match="force"):
        write_json(out, description)
    write_json(out, {"replaced": True}, force=True)
    assert json.loads(out.read_text()) == {"replaced": True}
    fig = reach_figure(robot, description, tmp_path / "reach.png")
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reach.json", "reach.png"]  # no temp files left


def test_cli_registers_and_refuses_to_overwrite(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="peeropt")
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "reach.json"
    out.write_text("{}")
    args = parser.parse_args(["reach", "--robot", str(ANYMAL), "--out", str(out)])
    with pytest.raises(OutputExistsError, match="--force"):  # `peeropt reach` reports it with exit 2
        args.func(args)
    assert out.read_text() == "{}"
