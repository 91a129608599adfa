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


CASES = {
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
def test_experiment_runs_on_a_tiny_config(name, tmp_path):
    case = CASES[name]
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
