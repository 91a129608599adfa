"""Each experiment runs on a tiny config into a temporary folder, writes its outputs and gives sane numbers.

The table `CASES` holds, per experiment, the overrides that shrink its real config (configs/experiments) and a
check of its result. Add a row for a new experiment. The tiny configs share one scene, image size and aperture
where they can, so the renderer compiles once for several of them.
"""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from experiments.common import load_config  # noqa: E402

# Shared by the tiny configs: a small image of one scene over one aperture (one renderer compilation).
TINY = {"scene": "dense_foliage", "seed": 2, "width_px": 64, "height_px": 48}


@dataclass(frozen=True)
class Case:
    module: str  # experiments.<module> with run(config, out_dir)
    config: str  # configs/experiments/<config>.toml, the base of the tiny config
    tiny: dict  # overrides of the base config
    outputs: tuple[str, ...]  # suffixes written beside the PNG (same stem)
    check: Callable[[dict, dict], None]  # check(result, json_written)


def _check_density(result, data):
    rows = data["rows"]
    assert data["sharded_vs_loop_max_abs_diff"] <= 1e-4
    clear, dense = rows[0], rows[-1]
    assert clear["density_measured"] < 0.02 and clear["centre_visible"] > 0.98
    assert abs(dense["density_measured"] - dense["density_requested"]) < 0.03
    for r in rows:
        # The mean per-pixel visibility is 1 - D (the model) and at least as many points are seen by some view
        # as by the centre view.
        assert abs(r["integral_visible_mean"] - (1 - r["density_measured"])) < 0.08
        assert r["seen_by_any"] >= r["centre_visible"] - 1e-6
        assert r["integral_visible_std"] <= r["centre_visible_std"] + 1e-6
    assert dense["ssim_integral"] > dense["ssim_centre"]
    assert dense["ssim_integral_masked"] > dense["ssim_integral"]
    assert result["key_numbers"]


def _check_samples_aperture(result, data):
    by_n = [r for r in data["rows"] if r["sweep"] == "samples"]
    by_a = [r for r in data["rows"] if r["sweep"] == "aperture"]
    assert by_n[0]["samples"] == 1
    assert by_n[-1]["ssim"] > by_n[0]["ssim"]  # more views, better integral
    assert by_n[-1]["seen_by_any"] > by_n[0]["seen_by_any"]
    assert by_a[-1]["ssim"] > by_a[0]["ssim"]  # a wider aperture decorrelates the occluders
    assert by_a[-1]["visible_std"] < by_a[0]["visible_std"]
    for r in data["rows"]:
        assert 1.0 <= r["n_eff_model"] <= r["samples"]
    # N = 1 is the centre image itself.
    assert abs(by_n[0]["ssim"] - data["centre"]["ssim"]) < 1e-3


def _check_masking(result, data):
    rgb, nir = data["rows"]["rgb"]["scores"], data["rows"]["nir"]["scores"]
    for m in ("vdvi", "depth", "ground_truth"):
        assert rgb[m]["ssim"] > rgb["none"]["ssim"], m  # masks help on RGB
    assert rgb["ground_truth"]["occluders_dropped"] == 1.0
    assert "RGB" in nir["vdvi"]["unavailable"] and "ssim" not in nir["vdvi"]  # no VDVI on one band
    assert nir["ground_truth"]["ssim"] > nir["none"]["ssim"]
    assert nir["depth"]["ssim"] > nir["none"]["ssim"]


def _check_focal_stack(result, data):
    d = np.asarray(data["depths_m"])
    assert len(d) == data["config"]["layers"]
    assert np.all(np.diff(d) > 0)  # near to far
    assert np.allclose(np.diff(1 / d), np.diff(1 / d)[0], rtol=1e-4)  # uniform in inverse depth
    assert d[0] == pytest.approx(data["config"]["near_m"]) and d[-1] == pytest.approx(data["config"]["far_m"])
    assert data["stack_seconds"] > 0 and data["single_integrals_seconds"] > 0
    assert all(np.isfinite(data["tenengrad"]))
    assert any("stack time" in k for k in result["key_numbers"])


def _check_camouflage(result, data):
    s = data["scores"]
    centre, integral = s["centre image"], next(v for k, v in s.items() if k.startswith("integral"))
    assert integral["edge_contrast"] > centre["edge_contrast"] + 0.02  # the car's texture stands out
    assert integral["ssim"] > centre["ssim"]
    assert data["target_pixels"] > 0 and data["background_pixels"] > 0


def _check_motions(result, data):
    rows = data["motions"]
    assert set(rows) == {"rotation", "horizontal", "diagonal", "optimised plan"}
    for name, r in rows.items():
        assert 0.0 < r["ssim"] <= 1.0 and np.isfinite(r["psnr_db"]), name
        assert 0.0 <= r["seen_fraction"] <= 1.0
    for name in ("rotation", "horizontal", "diagonal"):
        assert rows[name]["aperture_m"] > 0.05  # each reference motion runs at the reach's largest aperture


def _check_planning(result, data):
    rows = data["rows"]
    assert len(rows) == result["key_numbers"]["scenes"] >= 1
    for r in rows:
        # The plan starts from the best reference pattern and keeps the best: it never sees less.
        assert r["plan_seen"] >= r["ref_seen"] - 1e-6


def _check_visibility_model(result, data):
    assert result["key_numbers"]


def _check_scenes(result, data):
    for name, r in data["scenes"].items():
        assert 0.0 < r["ssim_centre"] < 1.0 and 0.0 < r["ssim_integral"] <= 1.0, name


def _check_reach(result, data):
    k = result["key_numbers"]
    assert 15 < k["motion-plane extent x (cm)"] < 40 and 10 < k["motion-plane extent y (cm)"] < 30
    assert k["plan poses reachable"] == len(data["plan_offsets_m"])


def _check_real_data(result, data):
    assert data["images"] == 382 and len(data["stack_world_z"]) >= 2
    assert all(p["covered"] > 0.5 for p in data["planes"])


def _check_autofocus_f0(result, data):
    # The chosen plane lies between the cameras (z ~ -26 m) and a few metres below the terrain.
    assert -25.0 < result["world_z"] < 5.0


# Needs ../shared/data/aos_f0 (skipped where it is absent).
SHARED = {"real_data", "autofocus_f0"}
# Needs mujoco-mjx (a locked dependency; skipped only where an environment lacks it or one of its needs).
NEEDS_MJX = {"reach"}

CASES = {
    "motions": Case("motions", "motions",
                    {"robot": "", "reach_json": "", "samples": 6, "size": [64, 48], "grid": [16, 12],
                     "plan_width": 64},
                    (".json",), _check_motions),
    "planning": Case("planning_table", "planning_table",
                     {k: v for k, v in load_config("planning_table_tiny").items() if k != "output"},
                     (".json", ".csv"), _check_planning),
    "visibility_model": Case("visibility_model", "visibility_model",
                             {k: v for k, v in load_config("visibility_model_tiny").items() if k != "output"},
                             (".json",), _check_visibility_model),
    "scenes": Case("fig_scenes", "scenes",
                   {"scenes": ["sparse_foliage"], "samples": 5, "width_px": 64, "height_px": 48},
                   (".json",), _check_scenes),
    "reach": Case("reach", "reach", {"reach_samples": 200, "samples": 6, "grid": [16, 12], "plan_width": 64},
                  (".json",), _check_reach),
    "real_data": Case("real_data", "real_data", {"world_z": [0.0], "stack_world_z": [-9.0, 0.0]},
                      (".json",), _check_real_data),
    "autofocus_f0": Case("autofocus_f0", "autofocus_f0", {"near": 20.0, "far": 34.0, "max_pixels": 4096},
                         (".json",), _check_autofocus_f0),
    "density_sweep": Case("density_sweep", "density_sweep",
                          {**TINY, "densities": [0.0, 0.7], "example_densities": [0.7], "samples": 9},
                          (".json", ".csv"), _check_density),
    "samples_aperture": Case("samples_aperture", "samples_aperture",
                             {**TINY, "density": 0.6, "samples": [1, 3, 9], "apertures_m": [0.03, 0.3],
                              "fixed_aperture_m": 0.3, "fixed_samples": 5},
                             (".json", ".csv"), _check_samples_aperture),
    "masking": Case("masking", "masking",
                    {**TINY, "samples": 9, "aperture_m": 0.3, "depth_ramp": [-0.1, -0.3, 0.1]},
                    (".json",), _check_masking),
    "focal_stack": Case("focal_stack", "focal_stack",
                        {**TINY, "samples": 7, "aperture_m": 0.3, "layers": 4, "near_m": 1.0, "far_m": 8.0,
                         "timing_repeats": 1},
                        (".json",), _check_focal_stack),
    "camouflage": Case("camouflage", "camouflage",
                       {"width_px": 128, "height_px": 96, "samples": 9, "region_margin_px": 2},
                       (".json",), _check_camouflage),
}


@pytest.mark.parametrize("name", list(CASES))
def test_experiment_runs_on_a_tiny_config(name, tmp_path, request):
    case = CASES[name]
    if name in SHARED:
        request.getfixturevalue("f0_dir")  # skips with a reason when ../shared is absent
    if name in NEEDS_MJX:
        pytest.importorskip("mujoco.mjx")
    config = {**load_config(case.config), **case.tiny}
    mod = importlib.import_module(f"experiments.{case.module}")
    result = mod.run(config, tmp_path)
    png = tmp_path / result["figure"]
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for suffix in case.outputs:
        assert (tmp_path / (png.stem + suffix)).is_file(), suffix
    data = json.loads((tmp_path / (png.stem + ".json")).read_text())
    assert isinstance(result.get("key_numbers"), dict) and result["key_numbers"]
    case.check(result, data)


def test_every_case_has_a_real_config_and_a_registry_entry():
    from experiments.registry import FIGURES

    modules = {module: config for module, config, _ in FIGURES.values()}
    for name, case in CASES.items():
        assert modules.get(f"experiments.{case.module}") == case.config, name
        real = load_config(case.config)
        unknown = set(case.tiny) - set(real)
        assert not unknown, f"{name}: tiny overrides {unknown} are not keys of configs/experiments/{case.config}.toml"


MULTI_DEVICE = """
import json, os, sys, tempfile
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
os.environ["JAX_PLATFORMS"] = "cpu"
sys.path.insert(0, {repo!r})
import jax
from experiments import density_sweep
from experiments.common import load_config
assert len(jax.devices()) == 2, jax.devices()
config = {{**load_config("density_sweep"), **{tiny!r}}}
out = density_sweep.run(config, tempfile.mkdtemp())
print(json.dumps({{"devices": out["devices"], "diff": out["sharded_vs_loop_max_abs_diff"]}}))
"""


@pytest.mark.slow
def test_density_sweep_over_two_host_devices_equals_a_loop():
    import subprocess

    # Three densities over two devices: the batch is padded, and the padding must not leak into the result.
    tiny = {**CASES["density_sweep"].tiny, "densities": [0.0, 0.4, 0.7], "example_densities": [0.7]}
    proc = subprocess.run([sys.executable, "-c", MULTI_DEVICE.format(repo=str(REPO), tiny=tiny)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["devices"] == 2
    assert got["diff"] <= 1e-4


def test_refine_eval_alignment_error_is_the_pixel_shift_on_the_target():
    """The pose-refinement evaluation's alignment error (px on the target): 0 for the true poses, and for one
    camera moved by delta across its axis in front of a fronto-parallel plane at d, fx delta / d on every grid
    point (RMS over the other images: divided by sqrt(N - 1)); the same move along the axis moves the target less."""
    import dataclasses

    import peeropt as po
    from experiments.refine_poses_eval import alignment_px

    d = 3.0
    rec, _ = po.plane_recording(width=40, height=30, samples=5, aperture=0.2, distance=d,
                                texture=po.random_texture(0, cell=0.1))
    v = len(rec) // 2
    R_v, c_v = np.asarray(rec.rotation[v], np.float64), np.asarray(rec.translation[v], np.float64)
    n_w = R_v @ np.array([0.0, 0.0, 1.0])
    plane = {"normal": n_w.tolist(), "offset": float(n_w @ (c_v + d * n_w))}
    assert alignment_px(rec, rec, v, plane) == 0.0
    t = np.array(rec.translation, np.float64)
    t[0] += np.asarray(rec.rotation[0], np.float64) @ np.array([0.01, 0.0, 0.0])
    moved = dataclasses.replace(rec, translation=t)
    want = float(rec.fx[0]) * 0.01 / d / np.sqrt(len(rec) - 1)
    assert alignment_px(moved, rec, v, plane) == pytest.approx(want, rel=1e-3)
    t[0] = rec.translation[0] + np.asarray(rec.rotation[0], np.float64) @ np.array([0.0, 0.0, 0.01])
    assert alignment_px(dataclasses.replace(rec, translation=t), rec, v, plane) < 0.5 * want
