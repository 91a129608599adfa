"""A fresh install: dependency ranges and the lock agree, the environment is the lock, and a wheel built from
the checkout installs from the lock into a new virtual environment and runs on its own outside the checkout."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2
import pytest

REPO = Path(__file__).resolve().parents[1]
LOCK = REPO / "uv.lock"


def _lock_versions() -> dict[str, set[str]]:
    doc = tomllib.loads(LOCK.read_text())
    out: dict[str, set[str]] = {}
    for pkg in doc["package"]:
        out.setdefault(pkg["name"], set()).add(pkg.get("version", ""))
    return out


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _uv() -> str:
    beside = Path(sys.executable).parent / "uv"
    found = str(beside) if beside.is_file() else shutil.which("uv")
    if not found:
        pytest.skip("uv is not installed in this environment (`make test` installs it from the lock)")
    return found


def _clean_env(**extra) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("VIRTUAL_ENV", "UV_PROJECT_ENVIRONMENT", "PYTHONPATH", "JAX_PLATFORMS")}
    env.update(UV_PYTHON_DOWNLOADS="never", **extra)
    return env


def test_mujoco_and_mjx_ranges_and_lock_are_one_release_line():
    deps = {re.split(r"[<>=!~ ]", d, maxsplit=1)[0]: d for d in _pyproject()["project"]["dependencies"]}
    line = re.compile(r">=\s*(\d+\.\d+)[^,]*,\s*<\s*(\d+\.\d+)")
    ranges = {name: line.search(deps[name]).groups() for name in ("mujoco", "mujoco-mjx")}
    assert ranges["mujoco"] == ranges["mujoco-mjx"], ranges
    versions = _lock_versions()
    (mj,), (mjx,) = versions["mujoco"], versions["mujoco-mjx"]
    assert mj.split(".")[:2] == mjx.split(".")[:2], (mj, mjx)


def test_uv_version_is_pinned_once():
    """The Makefile bootstraps the uv that pyproject's dev group pins and the lock holds."""
    make = re.search(r"^UV_VERSION := (\S+)$", (REPO / "Makefile").read_text(), re.M).group(1)
    (dev,) = _pyproject()["dependency-groups"]["dev"]
    assert dev == f"uv=={make}"
    assert _lock_versions()["uv"] == {make}


def test_environment_matches_lock():
    """`make test` runs in the checkout's .venv, which must hold exactly the locked versions."""
    if Path(sys.prefix).resolve() != (REPO / ".venv").resolve():
        pytest.skip(f"not running in the checkout's .venv ({sys.prefix}); the lock describes that one only")
    proc = subprocess.run(
        [_uv(), "sync", "--locked", "--extra", "test", "--check", "--offline"],
        cwd=REPO, env=_clean_env(UV_PROJECT_ENVIRONMENT=str(REPO / ".venv")),
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"the environment differs from uv.lock:\n{proc.stdout}{proc.stderr}"


def _run(cmd, cwd, env, timeout=600):
    proc = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{proc.stdout[-3000:]}{proc.stderr[-3000:]}"
    return proc


@pytest.mark.slow
def test_wheel_from_the_lock_runs_outside_the_checkout(tmp_path):
    if Path(sys.prefix).resolve() != (REPO / ".venv").resolve():
        # `uv build` resolves the build backend from the registry: only `make test` (which set up .venv from
        # the registry) is sure to reach it; another interpreter may run where there is no network.
        pytest.skip(f"not running in the checkout's .venv ({sys.prefix}); the build needs the package registry")
    uv = _uv()
    env = _clean_env()
    dist, venv, empty = tmp_path / "dist", tmp_path / "venv", tmp_path / "empty"
    empty.mkdir()
    # sdist first, the wheel from the unpacked sdist: the configs must travel through both.
    _run([uv, "build", "--out-dir", dist, REPO], cwd=tmp_path, env=env)
    (wheel,) = dist.glob("peeropt-*.whl")
    req = tmp_path / "requirements.txt"
    _run([uv, "export", "--frozen", "--no-dev", "--no-emit-project", "--format", "requirements.txt",
          "--quiet", "-o", req], cwd=REPO, env=env)
    _run([uv, "venv", "--quiet", "--python", sys.executable, venv], cwd=tmp_path, env=env)
    py = venv / "bin" / "python"
    _run([uv, "pip", "install", "--quiet", "--python", py, "-r", req], cwd=tmp_path, env=env)
    _run([uv, "pip", "install", "--quiet", "--python", py, "--no-deps", wheel], cwd=tmp_path, env=env)
    _run([uv, "pip", "check", "--python", py], cwd=tmp_path, env=env)

    # The package and the robot configs with their MJCF models come from the new environment (loading the model,
    # no inverse kinematics), with mujoco.mjx's optional-backend messages kept out of the terminal. One process
    # for both: each start imports jax and mujoco again.
    check = _run([py, "-c", "import peeropt; print(peeropt.__file__); "
                  "from peeropt._robot.model import _mjx, load_robot_config; _mjx(); "
                  "c = load_robot_config('anymal_like'); assert c.model.is_file(), c.model; print(c.model)"],
                 cwd=empty, env=env)
    where, model = check.stdout.strip().splitlines()[-2:]
    assert Path(where).resolve().is_relative_to(venv.resolve()), where
    assert Path(model).resolve().is_relative_to(venv.resolve()), model
    assert "warp" not in (check.stdout + check.stderr).lower(), check.stdout + check.stderr

    peeropt = venv / "bin" / "peeropt"
    # A tiny job by the names of packaged configs: simulate a scene and integrate it. (`peeropt demo --quick`
    # is the same path with the robot's reach and planning on top: about 2 minutes, too long for the suite.)
    sim = _run([peeropt, "simulate", "sparse_foliage", "--samples", "4", "--size", "48x32", "--out", "sim"],
               cwd=empty, env=env)
    made = _run([peeropt, "integrate", "sim", "--distance", "4", "--out", "sim.png"], cwd=empty, env=env)
    quiet = sim.stdout + sim.stderr + made.stdout + made.stderr
    assert "Warning" not in quiet and "Traceback" not in quiet, quiet
    image = cv2.imread(str(empty / "sim.png"), cv2.IMREAD_UNCHANGED)
    assert image.shape[:2] == (32, 48) and image.std() > 1.0  # a real picture, not a blank

    # An existing output is refused before any work.
    (empty / "demo").mkdir()
    again = subprocess.run([peeropt, "demo", "--quick", "--out", "demo"], cwd=empty, env=env,
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "exists" in again.stderr and "Traceback" not in again.stderr

    # The study's figures need the repository's experiments/: one line saying so.
    fig = subprocess.run([peeropt, "figures"], cwd=empty, env=env, capture_output=True, text=True, timeout=120)
    assert fig.returncode == 2, fig.stderr
    lines = fig.stderr.strip().splitlines()
    assert len(lines) == 1 and "experiments" in lines[0] and "checkout" in lines[0], fig.stderr
