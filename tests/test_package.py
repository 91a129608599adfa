"""The package: `import peeropt` and the integrator work without mujoco, matplotlib, triton or jax-triton."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SCRIPT = textwrap.dedent(
    """
    import sys

    class Block:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("mujoco", "matplotlib", "triton", "jax_triton"):
                raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
            return None

    sys.meta_path.insert(0, Block())
    import numpy as np
    import peeropt as po
    from peeropt._scenes.synthetic import plane_recording

    rec, _ = plane_recording(width=32, height=24, samples=3)
    out = po.integrate(rec, po.Plane.at_distance(4.0))
    assert out.image.shape == (24, 32, 1) and float(out.weight.max()) == 3.0
    m = po.horizontal_shift(0.2, 5)
    assert np.asarray(m.offsets).shape == (5, 2)
    assert not any(k.split(".")[0] in ("mujoco", "matplotlib", "triton", "jax_triton") for k in sys.modules)
    print("OK")
    """
)


def test_import_and_integrate_without_mujoco_or_matplotlib():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("OK")


def test_configs_resolve_by_name_or_path(tmp_path):
    from peeropt._io.resources import ConfigNotFoundError, config_names, resolve_config

    assert {"fence_foliage", "sparse_foliage"} <= set(config_names("scenes"))
    assert {"anymal_like", "small_quadruped"} <= set(config_names("robots"))
    p = resolve_config("scenes", "fence_foliage")
    assert p.is_file() and p.name == "fence_foliage.toml"
    assert resolve_config("robots", "anymal_like").parent.name == "robots"
    # Anything with a suffix or a directory part is a path, used as it is (a missing file stays missing).
    assert resolve_config("scenes", "fence_foliage.toml") == Path("fence_foliage.toml")
    assert resolve_config("scenes", tmp_path / "x") == tmp_path / "x"
    # A file of that bare name in the working directory wins over the packaged config.
    local = tmp_path / "fence_foliage"
    local.write_text("name = 'mine'\n")
    cwd = os.getcwd()
    try:
        os.chdir(tmp_path)
        assert resolve_config("scenes", "fence_foliage") == Path("fence_foliage")
    finally:
        os.chdir(cwd)
    with pytest.raises(ConfigNotFoundError, match=r"no scene config named 'no_such_scene' \(known: .*fence_foliage"):
        resolve_config("scenes", "no_such_scene")


def test_scene_and_robot_loaders_take_names():
    import peeropt as po
    from peeropt._robot.model import load_robot_config

    assert po.load_scene("fence_foliage").name == "fence_foliage"
    cfg = load_robot_config("anymal_like")
    assert cfg.model.is_file() and cfg.model.suffix == ".xml"


def test_cli_names_an_unknown_config(tmp_path, capsys):
    from peeropt._cli.main import main

    assert main(["simulate", "no_such_scene", "--out", str(tmp_path / "sim")]) == 2
    err = capsys.readouterr().err
    assert "no_such_scene" in err and "fence_foliage" in err
    assert not (tmp_path / "sim").exists()
