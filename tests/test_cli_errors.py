"""Bad input on every command: exit 2, a message naming the option or file and the problem, no traceback, and
nothing left at the output path; SIGTERM and SIGKILL leave no temporaries behind (the next run removes stale
ones)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import peeropt as po
from peeropt._cli.main import main
from peeropt._scenes.synthetic import plane_recording

ROOT = Path(__file__).resolve().parents[1]
SCENE = str(ROOT / "configs" / "scenes" / "sparse_foliage.toml")
SMALL = ["--size", "48x32", "--samples", "4"]
ROBOT_TOML = (ROOT / "configs" / "robots" / "small_quadruped.toml").read_text()


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    """A small recording and the same with all-zero masks."""
    base = tmp_path_factory.mktemp("recs")
    rec, _ = plane_recording(width=48, height=32, samples=5, aperture=0.2, dtype=np.uint8)
    po.save_recording(rec, base / "rec")
    po.save_recording(rec.with_masks(np.zeros(rec.images.shape[:3], np.float32)), base / "masked")
    return base


def _robot(tmp: Path, text: str, name: str = "bad.toml") -> str:
    (tmp / name).write_text(text)
    return str(tmp / name)


def _robot_edit(old: str, new: str):
    assert old in ROBOT_TOML
    return lambda tmp: _robot(tmp, ROBOT_TOML.replace(old, new))


def _truncated_model(tmp: Path) -> str:
    xml = (ROOT / "peeropt" / "assets" / "small_quadruped.xml").read_text()
    (tmp / "cut.xml").write_text(xml[: len(xml) // 2])
    return _robot(tmp, ROBOT_TOML.replace('model = "small_quadruped.xml"', 'model = "cut.xml"'))


def _scene(text: str):
    def make(tmp: Path) -> str:
        (tmp / "scene.toml").write_text(text)
        return str(tmp / "scene.toml")

    return make


def _file(tmp: Path) -> str:
    (tmp / "file.txt").write_text("not a folder")
    return str(tmp / "file.txt" / "demo")


# (id, argv (strings; "{rec}", "{masked}", "{out}" and "{x}" are filled in, a callable gets tmp_path), the output
# that must not appear, the words the error must contain)
CASES = [
    ("sim-samples-0", ["simulate", SCENE, "--size", "48x32", "--samples", "0", "--out", "{out}"], ["--samples",
                                                                                                  "positive"]),
    ("sim-samples-neg", ["simulate", SCENE, "--samples", "-5", "--out", "{out}"], ["--samples", "positive"]),
    ("sim-seed-neg", ["simulate", SCENE, *SMALL, "--seed", "-1", "--out", "{out}"], ["--seed", "non-negative"]),
    ("sim-aperture-0", ["simulate", SCENE, *SMALL, "--aperture", "0", "--out", "{out}"], ["--aperture", "positive"]),
    ("sim-aperture-huge", ["simulate", SCENE, *SMALL, "--aperture", "1000", "--out", "{out}"],
     ["--aperture 1000", "target", "expected"]),
    ("sim-aperture-nan", ["simulate", SCENE, *SMALL, "--aperture", "nan", "--out", "{out}"], ["--aperture", "finite"]),
    ("sim-rotation-chord", ["simulate", SCENE, *SMALL, "--motion", "rotation", "--aperture", "0.9", "--out", "{out}"],
     ["--aperture", "chord"]),
    ("sim-memory", ["simulate", SCENE, "--size", "48x32", "--samples", "1000000000", "--out", "{out}"],
     ["--samples 1000000000", "GiB"]),
    ("sim-size", ["simulate", SCENE, "--size", "0x5", "--out", "{out}"], ["--size", "2x2"]),
    ("sim-fov", ["simulate", SCENE, *SMALL, "--fov", "200", "--out", "{out}"], ["--fov", "(0, 180)"]),
    ("sim-motion", ["simulate", SCENE, *SMALL, "--motion", "spiral", "--out", "{out}"], ["--motion", "spiral"]),
    ("sim-motion-file", ["simulate", SCENE, *SMALL, "--motion", "{x}/none.json", "--out", "{out}"],
     ["none.json", "motion file"]),
    ("scene-no-target", ["simulate", _scene('name = "x"\n[foliage]\ndensity = 0.3\n'), *SMALL, "--out", "{out}"],
     ["scene.toml", "[target]"]),
    ("scene-empty", ["simulate", _scene(""), *SMALL, "--out", "{out}"], ["scene.toml", "empty", "[target]"]),
    ("scene-no-distance", ["simulate", _scene('[target]\nkind = "plane"\n'), *SMALL, "--out", "{out}"],
     ["scene.toml", "distance_m"]),
    ("int-tilt-nan", ["integrate", "{rec}", "--distance", "4", "--tilt-x", "nan", "--out", "{out}.png"],
     ["--tilt-x", "finite"]),
    ("int-tilt-95", ["integrate", "{rec}", "--distance", "4", "--tilt-y", "95", "--out", "{out}.png"],
     ["--tilt-y", "(-90, 90)"]),
    ("int-weight-jpg", ["integrate", "{rec}", "--distance", "4", "--out", "{out}.png", "--weight-out", "{x}/w.jpg"],
     ["--weight-out", ".png"]),
    ("int-out-jpg", ["integrate", "{rec}", "--distance", "4", "--out", "{out}.jpg"], ["--out", ".png"]),
    ("int-view-neg", ["integrate", "{rec}", "--distance", "4", "--view", "-1", "--out", "{out}.png"],
     ["--view", "non-negative"]),
    ("int-view-range", ["integrate", "{rec}", "--distance", "4", "--view", "9", "--out", "{out}.png"],
     ["--view 9", "out of range", "0 to 4"]),
    ("int-distance-0", ["integrate", "{rec}", "--distance", "0", "--out", "{out}.png"], ["--distance", "positive"]),
    ("int-surface-missing", ["integrate", "{rec}", "--surface", "{x}/none.toml", "--out", "{out}.png"],
     ["--surface", "none.toml", "not found"]),
    ("int-fov-0", ["integrate", "{rec}", "--fov", "0", "--distance", "4", "--out", "{out}.png"], ["--fov"]),
    ("int-vdvi", ["integrate", "{rec}", "--distance", "4", "--vdvi", "2,0,1", "--out", "{out}.png"], ["--vdvi"]),
    ("int-recording-missing", ["integrate", "{x}/none", "--distance", "4", "--out", "{out}.png"],
     ["none", "no such file"]),
    ("stack-range", ["focal-stack", "{rec}", "--near", "1e-6", "--far", "1e6", "--layers", "3", "--out", "{out}"],
     ["--near", "[0.001, 100000]"]),
    ("stack-order", ["focal-stack", "{rec}", "--near", "5", "--far", "2", "--layers", "3", "--out", "{out}"],
     ["--near 5", "--far 2"]),
    ("stack-layers", ["focal-stack", "{rec}", "--near", "2", "--far", "5", "--layers", "0", "--out", "{out}"],
     ["--layers", "positive"]),
    ("stack-memory", ["focal-stack", "{rec}", "--near", "2", "--far", "5", "--layers", "100000000000", "--out",
                      "{out}"], ["--layers 100000000000", "GiB"]),
    ("stack-masks", ["focal-stack", "{masked}", "--near", "2", "--far", "5", "--layers", "2", "--out", "{out}"],
     ["remove every pixel"]),
    ("view-index-neg", ["view", "{rec}", "--index", "-1", "--out", "{out}.png"], ["--index", "non-negative"]),
    ("view-index-range", ["view", "{rec}", "--index", "99", "--out", "{out}.png"], ["--index 99", "out of range"]),
    ("af-masks", ["autofocus", "{masked}", "--json", "{out}.json"], ["masks", "remove every pixel"]),
    ("af-json-suffix", ["autofocus", "{rec}", "--json", "{out}.txt"], ["--json", ".json"]),
    ("af-near-0", ["autofocus", "{rec}", "--near", "0", "--far", "5", "--json", "{out}.json"], ["--near"]),
    ("af-near-only", ["autofocus", "{rec}", "--near", "2", "--json", "{out}.json"], ["--near", "--far"]),
    ("af-roi", ["autofocus", "{rec}", "--roi", "0,0,1000,10", "--json", "{out}.json"], ["--roi", "48 x 32"]),
    ("af-ratio", ["autofocus", "{rec}", "--ratio", "2", "--json", "{out}.json"], ["--ratio", "[0, 1]"]),
    ("plan-samples", ["plan", SCENE, "--robot", "small_quadruped", "--samples", "0", "--out", "{out}.json"],
     ["--samples", "positive"]),
    ("plan-focus", ["plan", SCENE, "--robot", "small_quadruped", "--samples", "4", "--focus", "-2", "--out",
                    "{out}.json"], ["--focus", "positive"]),
    ("plan-grid", ["plan", SCENE, "--robot", "small_quadruped", "--samples", "4", "--grid", "0", "0", "--out",
                   "{out}.json"], ["--grid", "positive"]),
    ("plan-width", ["plan", SCENE, "--robot", "small_quadruped", "--samples", "4", "--width", "0", "--out",
                    "{out}.json"], ["--width", "positive"]),
    ("plan-figure", ["plan", SCENE, "--robot", "small_quadruped", "--samples", "4", "--out", "{out}.json",
                     "--figure", "{x}/f.gif"], ["--figure", ".png"]),
    ("plan-out", ["plan", SCENE, "--robot", "small_quadruped", "--samples", "4", "--out", "{out}.png"],
     ["--out", ".json"]),
    ("plan-memory", ["plan", SCENE, "--robot", "small_quadruped", "--samples", "1000000000", "--out", "{out}.json"],
     ["--samples 1000000000", "GiB"]),
    ("plan-robot-json", ["plan", SCENE, "--robot", "{x}/none.json", "--samples", "4", "--out", "{out}.json"],
     ["--robot", "none.json", "not found"]),
    ("reach-samples", ["reach", "--robot", "small_quadruped", "--samples", "0", "--out", "{out}.json"],
     ["--samples", "positive"]),
    ("reach-seed", ["reach", "--robot", "small_quadruped", "--seed", "-1", "--out", "{out}.json"],
     ["--seed", "non-negative"]),
    ("reach-figure", ["reach", "--robot", "small_quadruped", "--out", "{out}.json", "--figure", "{x}/f.gif"],
     ["--figure", ".png"]),
    ("robot-missing", ["reach", "--robot", "{x}/none.toml", "--out", "{out}.json"], ["none.toml", "not found"]),
    ("robot-toml", ["reach", "--robot", lambda t: _robot(t, "name = [\n"), "--out", "{out}.json"],
     ["bad.toml", "TOML"]),
    ("robot-no-stance", ["reach", "--robot", lambda t: _robot(t, ROBOT_TOML.split("[stance]")[0] + "[camera]"
                                                      + ROBOT_TOML.split("[camera]")[1]), "--out", "{out}.json"],
     ["bad.toml", "no [stance] table"]),
    ("robot-no-camera", ["reach", "--robot", lambda t: _robot(t, ROBOT_TOML.replace(
        '[camera]\nsite = "camera"\nrpy_deg = [-10.0, 0.0, 0.0]', "")), "--out", "{out}.json"],
     ["bad.toml", "[camera]"]),
    ("robot-no-model", ["reach", "--robot", _robot_edit('model = "small_quadruped.xml"', ""), "--out", "{out}.json"],
     ["bad.toml", "model"]),
    ("robot-model-missing", ["reach", "--robot", _robot_edit('model = "small_quadruped.xml"', 'model = "none.xml"'),
                             "--out", "{out}.json"], ["bad.toml", "none.xml", "not found"]),
    ("robot-model-cut", ["reach", "--robot", _truncated_model, "--out", "{out}.json"],
     ["bad.toml", "cut.xml", "mujoco cannot load"]),
    ("robot-foot-site", ["reach", "--robot", _robot_edit('"FL_FOOT"', '"NO_FOOT"'), "--out", "{out}.json"],
     ["bad.toml", "stance.feet[0]", "NO_FOOT", "not a site"]),
    ("robot-footholds", ["reach", "--robot", _robot_edit("[0.19, 0.13, 0.0], [0.19, -0.13, 0.0], ",
                                                         "[0.19, 0.13, 0.0], "), "--out", "{out}.json"],
     ["bad.toml", "4 feet but 3 footholds"]),
    ("robot-speed-0", ["reach", "--robot", _robot_edit("max_linear_speed = 0.4", "max_linear_speed = 0"),
                       "--out", "{out}.json"], ["bad.toml", "limits.max_linear_speed = 0", "> 0"]),
    ("robot-accel-neg", ["reach", "--robot", _robot_edit("max_linear_accel = 1.5", "max_linear_accel = -1.5"),
                         "--out", "{out}.json"], ["bad.toml", "limits.max_linear_accel = -1.5", "> 0"]),
    ("robot-range", ["reach", "--robot", _robot_edit("max_linear_accel = 1.5", "max_linear_accel = 1.5\n"
                                                     "joint_ranges_deg = { FL_KFE = [10.0, -150.0] }"),
                     "--out", "{out}.json"], ["bad.toml", "joint_ranges_deg.FL_KFE", "lo < hi"]),
    ("robot-unknown-key", ["reach", "--robot", _robot_edit("max_linear_accel = 1.5", "max_linear_acel = 1.5"),
                           "--out", "{out}.json"], ["bad.toml", "max_linear_acel"]),
    ("demo-not-dir", ["demo", "--quick", "--out", _file], ["demo", "not a directory"]),
    ("figures-configs", ["figures", "--only", "x", "--configs", "{x}/none", "--out", "{out}"],
     ["--configs", "none"]),
]


def _fill(argv, tmp_path, recs):
    out = []
    for a in argv:
        a = a(tmp_path) if callable(a) else a
        out.append(a.format(rec=recs / "rec", masked=recs / "masked", out=tmp_path / "out", x=tmp_path))
    return out


def _leftovers(tmp_path: Path) -> list[str]:
    return sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(("out", ".out", "demo")))


@pytest.mark.parametrize("argv, words", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_exits_2_naming_the_problem(argv, words, tmp_path, recs, capsys):
    status = main(_fill(argv, tmp_path, recs))
    err = capsys.readouterr().err
    assert status == 2, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert f"peeropt {argv[0]}: error:" in last
    for w in words:
        assert w in last, (w, last)
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("command", [
    ["simulate", SCENE, *SMALL, "--out", "{out}"],
    ["integrate", "{rec}", "--distance", "4", "--out", "{out}"],
    ["focal-stack", "{rec}", "--near", "2", "--far", "5", "--layers", "2", "--out", "{out}"],
    ["view", "{rec}", "--index", "0", "--out", "{out}"],
    ["convert", "{rec}", "--out", "{out}"],
    ["autofocus", "{rec}", "--json", "{out}"],
    ["plan", SCENE, "--robot", "small_quadruped", "--samples", "4", "--out", "{out}"],
    ["reach", "--robot", "small_quadruped", "--out", "{out}"],
    ["demo", "--quick", "--out", "{out}"],
], ids=lambda c: c[0])
def test_existing_output_refused_before_work_on_every_command(command, tmp_path, recs, capsys):
    suffix = {"integrate": ".png", "view": ".png", "autofocus": ".json", "plan": ".json", "reach": ".json"}
    out = tmp_path / ("out" + suffix.get(command[0], ""))
    out.write_text("keep")
    argv = [a.replace("{out}", str(out)) if isinstance(a, str) else a for a in command]
    t0 = time.perf_counter()
    assert main(_fill(argv, tmp_path, recs)) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "exists already" in err and "--force" in err and "force=True" not in err
    assert out.read_text() == "keep"
    assert time.perf_counter() - t0 < 5.0  # refused before loading or compiling anything


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_read_only_folder_refused_before_work(tmp_path, capsys):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        t0 = time.perf_counter()
        assert main(["demo", "--quick", "--out", str(folder / "demo")]) == 2
        err = capsys.readouterr().err
        assert "cannot be written" in err and "Traceback" not in err
        assert time.perf_counter() - t0 < 5.0 and list(folder.iterdir()) == []
    finally:
        folder.chmod(0o755)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux /proc (a folder nobody can write)")
def test_unwritable_folder_refused_before_work(capsys):
    assert main(["demo", "--quick", "--out", "/proc/peeropt-demo"]) == 2
    err = capsys.readouterr().err
    assert "/proc/peeropt-demo: cannot be written" in err and "Traceback" not in err


def test_plan_checks_the_robot_model_before_work(tmp_path, capsys):
    bad = _robot(tmp_path, ROBOT_TOML.replace('site = "camera"', 'site = "no_camera"'))
    assert main(["plan", SCENE, "--robot", bad, "--samples", "4", "--out", str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err
    assert "camera.site = 'no_camera' is not a site" in err and not (tmp_path / "p.json").exists()


def test_library_message_names_force(tmp_path):
    from peeropt._io.files import atomic_path

    (tmp_path / "a.txt").write_text("x")
    with pytest.raises(po.OutputExistsError, match=r"force=True") as info, atomic_path(tmp_path / "a.txt"):
        pass
    assert isinstance(info.value, FileExistsError) and info.value.path == tmp_path / "a.txt"


def test_a_bug_is_a_traceback_and_exit_1(monkeypatch, tmp_path, recs, capsys):
    import peeropt._cli.main as cli

    def broken(*a, **k):
        raise IndexError("a bug, not a user error")

    monkeypatch.setattr(cli, "surface_from_args", broken)
    status = main(_fill(["integrate", "{rec}", "--distance", "4", "--out", "{out}.png"], tmp_path, recs))
    err = capsys.readouterr().err
    assert status == 1 and "Traceback" in err and "IndexError: a bug" in err and "internal error" in err


def test_builtin_bases_kept():
    assert issubclass(po.RobotConfigError, ValueError) and issubclass(po.OptionError, ValueError)
    assert issubclass(po.IndexOutOfRangeError, IndexError)
    rec, _ = plane_recording(width=8, height=8, samples=2)
    with pytest.raises(IndexError, match="out of range"):
        rec.camera(5)


# ---------------------------------------------------------------------------------------------- faults

_CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from peeropt._cli.main import sigterm_as_interrupt
    from peeropt._io.files import atomic_dir, atomic_path

    kind, out = sys.argv[1], Path(sys.argv[2])
    with sigterm_as_interrupt():
        try:
            with (atomic_dir(out) if kind == "dir" else atomic_path(out)) as tmp:
                (tmp / "part" if kind == "dir" else tmp).write_text("partial")
                print("inside", flush=True)
                time.sleep(60)
        except KeyboardInterrupt:
            sys.exit(143)
""")


def _child(kind: str, out: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, kind, str(out)], stdout=subprocess.PIPE, text=True,
                            env=env, cwd=ROOT)
    assert proc.stdout.readline().strip() == "inside"
    return proc


def test_sigterm_inside_atomic_dir_leaves_no_temporary(tmp_path):
    out = tmp_path / "result"
    proc = _child("dir", out)
    assert any(p.name.startswith(".result.") for p in tmp_path.iterdir())
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 143
    assert list(tmp_path.iterdir()) == []


def test_stale_temporaries_of_a_killed_run_are_removed_by_the_next(tmp_path):
    from peeropt._io.files import STALE_AGE_S, atomic_path

    out = tmp_path / "plan.json"
    proc = _child("file", out)
    proc.kill()
    proc.wait(timeout=30)
    (left,) = [p for p in tmp_path.iterdir() if p.name.startswith(".plan.")]
    other = tmp_path / ".plan.1.abc.txt"  # another output's temporary (different suffix): never touched
    other.write_text("x")
    alive = tmp_path / f".plan.{os.getpid()}.live.json"  # a live process's: never touched
    alive.write_text("x")
    old = time.time() - 2 * STALE_AGE_S
    for p in (left, other, alive):
        os.utime(p, (old, old))
    fresh = tmp_path / ".plan.4194305.fresh.json"  # a dead pid but young: kept (the rule needs both)
    fresh.write_text("x")
    with atomic_path(out) as tmp:
        tmp.write_text("{}")
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted([out.name, other.name, alive.name, fresh.name])
