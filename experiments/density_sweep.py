"""Figure 2: occlusion density sweep. Visibility and SSIM of the focused integral against the centre image for
foliage densities D in [0, 0.9], with the statistical visibility model's prediction.

One recording per density of the same scene and motion (the leaves of one seed are nested in D). The
recordings have one shape, so they are stacked and integrated with `sharded_map`, which spreads them over
every JAX device; on request the same integrals are recomputed in a plain loop and the largest difference is
reported (it must be 0 up to float rounding).

Measured on the evaluation pixels (the target, seen by every view of the integral):
- centre visible fraction: share of those pixels not hidden in the centre view (= 1 - D by calibration);
- per-pixel visibility v of the integral: the share of views that see the target point (ground-truth masks),
  its mean and standard deviation over the pixels, and the share of points seen by at least one view;
- SSIM / PSNR of the centre image and of the integral (without masks) against the clean reference.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def _integrals(images, alpha, cameras, view, focus_m: float, check_loop: bool):
    """Unmasked and ground-truth-masked integrals of B stacked recordings, spread over the devices."""
    import jax
    import jax.numpy as jnp

    import peeropt as po
    from peeropt import sharded_map

    plane = po.Plane.at_distance(jnp.float32(focus_m))

    def one(item):
        plain = po.integrate_arrays(item["images"], cameras, view, plane)
        masked = po.integrate_arrays(item["images"], cameras, view, plane, item["alpha"])
        return {"image": plain.image, "weight": plain.weight, "masked_image": masked.image,
                "masked_weight": masked.weight}

    batch = {"images": jnp.asarray(images), "alpha": jnp.asarray(alpha)}
    t0 = time.perf_counter()
    out = {k: np.asarray(v) for k, v in sharded_map(one, batch).items()}
    seconds = time.perf_counter() - t0
    diff = None
    if check_loop:
        f = jax.jit(one)
        loop = [f(jax.tree.map(lambda x: x[b], batch)) for b in range(images.shape[0])]
        diff = max(float(np.max(np.abs(np.stack([np.asarray(r[k]) for r in loop]) - out[k]))) for k in out)
    return out, seconds, diff


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from peeropt import LABELS, simulate

    out_dir = Path(out_dir)
    densities = [float(d) for d in config["densities"]]
    n, aperture, size = qm.capture(config)
    base = qm.load_scene(config["scene"])

    images, alphas, truths = [], [], []
    t0 = time.perf_counter()
    for d in densities:
        rec, gt = simulate(qm.with_foliage(base, density=d), "horizontal", samples=n, aperture=aperture, size=size,
                           seed=int(config["seed"]))
        images.append(rec.images)
        alphas.append(gt.alpha)
        truths.append(gt)
    render_s = time.perf_counter() - t0
    gt0 = truths[0]
    focus = float(gt0.target_distance)
    out, integrate_s, diff = _integrals(np.stack(images), np.stack(alphas), rec.cameras(), gt0.reference_camera,
                                        focus, bool(config["check_against_loop"]))

    z_o, s = qm.foliage_model_geometry(base)
    neff = float(qm.n_eff(n, aperture, z_o, focus, s))
    full = gt0.scene.sensor.full_scale
    centre = n // 2  # the middle view sits at the centre camera (offset 0 for odd N)
    rows, examples = [], {}
    for b, (d, gt) in enumerate(zip(densities, truths, strict=True)):
        target = gt.reference_labels == LABELS["target"]
        covered = out["weight"][b] >= float(config["covered_min_views_fraction"]) * n - 1e-3
        evaluate = target & covered
        vis = np.where(covered, out["masked_weight"][b] / np.maximum(out["weight"][b], 1e-9), 0.0)[evaluate]
        centre_alpha = gt.alpha[centre][evaluate]
        ref = gt.reference
        row = {
            "density_requested": d,
            "density_measured": float(gt.calibration.density),
            "centre_visible": float(centre_alpha.mean()),
            "centre_visible_std": float(centre_alpha.std()),
            "integral_visible_mean": float(vis.mean()),
            "integral_visible_std": float(vis.std()),
            "seen_by_any": float(np.mean(vis * n >= 0.5)),
            "model_visible_mean": float(qm.visible_mean(gt.calibration.density)),
            "model_visible_std": float(qm.visible_std(gt.calibration.density, neff)),
            "model_seen_by_any": float(qm.seen_by_any(gt.calibration.density, neff)),
            "ssim_centre": qm.ssim(images[b][centre], ref, evaluate, full),
            "ssim_integral": qm.ssim(out["image"][b], ref, evaluate, full),
            "ssim_integral_masked": qm.ssim(out["masked_image"][b], ref,
                                            evaluate & (out["masked_weight"][b] >= 0.5), full),
            "psnr_centre": qm.psnr(images[b][centre], ref, evaluate, full),
            "psnr_integral": qm.psnr(out["image"][b], ref, evaluate, full),
            "evaluated_pixels": int(evaluate.sum()),
        }
        centre_vis = max(row["centre_visible"], 1e-9)
        row["visibility_gain"] = row["seen_by_any"] / centre_vis
        row["model_visibility_gain"] = row["model_seen_by_any"] / max(row["model_visible_mean"], 1e-9)
        row["ssim_gain"] = row["ssim_integral"] / max(row["ssim_centre"], 1e-9)
        rows.append(row)
        examples[d] = (images[b][centre], out["image"][b], covered)

    col = lambda k: np.array([r[k] for r in rows])
    dm = col("density_measured")
    fig = plt.figure(figsize=(17, 7.6))
    grid = fig.add_gridspec(2, 1, height_ratios=[1.0, 0.8], hspace=0.18)
    top = grid[0].subgridspec(1, 4, wspace=0.3)
    dd = np.linspace(0.0, max(densities), 100)

    ax = fig.add_subplot(top[0])
    ax.plot(dm, col("centre_visible"), "o-", color="tab:gray", label="centre image: visible fraction")
    ax.plot(dm, col("integral_visible_mean"), "s-", color="tab:blue", label="integral: mean per-pixel visibility")
    ax.plot(dd, qm.visible_mean(dd), "--", color="tab:blue", lw=1, label="model: 1 - D")
    ax.plot(dm, col("seen_by_any"), "^-", color="tab:green", label="integral: seen by >= 1 view")
    ax.plot(dd, qm.seen_by_any(dd, neff), "--", color="tab:green", lw=1,
            label=f"model: 1 - D^N_eff (N_eff = {neff:.1f})")
    ax.set(xlabel="occlusion density D (measured, centre view)", ylabel="fraction of target points",
           title="visibility", ylim=(-0.02, 1.05))
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(top[1])
    ax.plot(dm, col("centre_visible_std"), "o-", color="tab:gray", label="centre image (measured)")
    ax.plot(dd, qm.visible_std(dd, 1.0), "--", color="tab:gray", lw=1, label="model, N_eff = 1: sqrt(D(1-D))")
    ax.plot(dm, col("integral_visible_std"), "s-", color="tab:blue", label=f"integral, N = {n} (measured)")
    ax.plot(dd, qm.visible_std(dd, neff), "--", color="tab:blue", lw=1,
            label=f"model: sqrt(D(1-D)/N_eff), N_eff = {neff:.1f}")
    ax.set(xlabel="occlusion density D", ylabel="std of per-pixel visibility", title="visibility spread over pixels")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(top[2])
    ax.plot(dm, col("ssim_centre"), "o-", color="tab:gray", label="centre image")
    ax.plot(dm, col("ssim_integral"), "s-", color="tab:blue", label="integral (no masks)")
    ax.plot(dm, col("ssim_integral_masked"), "d:", color="tab:purple", label="integral (ground-truth masks)")
    ax.set(xlabel="occlusion density D", ylabel="SSIM against the clean reference", title="SSIM (target pixels)",
           ylim=(0, 1.05))
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(top[3])
    ax.plot(dm, col("visibility_gain"), "^-", color="tab:green", label="visibility gain: seen by >= 1 view / centre")
    ax.plot(dd[dd < 1], qm.seen_by_any(dd[dd < 1], neff) / qm.visible_mean(dd[dd < 1]), "--", color="tab:green",
            lw=1, label="model: (1 - D^N_eff) / (1 - D)")
    ax.plot(dm, col("ssim_gain"), "v-", color="tab:red", label="SSIM gain: integral / centre")
    ax.set(xlabel="occlusion density D", ylabel="gain over the centre image (x)", title="gain of the integral")
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3)

    shown = [d for d in config["example_densities"] if d in examples]
    bottom = grid[1].subgridspec(1, 2 * len(shown), wspace=0.05)
    for i, d in enumerate(shown):
        c_img, i_img, cov = examples[d]
        qm.show(fig.add_subplot(bottom[2 * i]), c_img, f"D = {d:g}: centre image", full)
        qm.show(fig.add_subplot(bottom[2 * i + 1]), i_img, f"D = {d:g}: integral at {focus:g} m", full, cov)
    fig.suptitle(f"Occlusion density sweep on '{base.name}' (target at {focus:g} m, leaves {base.foliage.near_m:g}-"
                 f"{base.foliage.far_m:g} m, {n} views over a {aperture:g} m horizontal aperture)", fontsize=11)
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)

    stem = Path(config["output"]).stem
    numbers = {
        "config": config, "devices": len(jax.devices()), "n_eff_model": neff, "model_occluder_depth_m": z_o,
        "model_occluder_size_m": s, "focus_m": focus, "render_seconds": render_s,
        "integrate_seconds_incl_compile": integrate_s, "sharded_vs_loop_max_abs_diff": diff, "rows": rows,
    }
    save_json(numbers, out_dir / f"{stem}.json")
    qm.save_csv(rows, out_dir / f"{stem}.csv")
    hi = rows[-1]
    key = {
        "N_eff (model)": neff,
        f"SSIM centre at D = {hi['density_requested']:g}": hi["ssim_centre"],
        f"SSIM integral at D = {hi['density_requested']:g}": hi["ssim_integral"],
        f"seen by >= 1 view at D = {hi['density_requested']:g} (model)":
            f"{hi['seen_by_any']:.3f} ({hi['model_seen_by_any']:.3f})",
        f"visibility gain at D = {hi['density_requested']:g} (model)":
            f"{hi['visibility_gain']:.2f} ({hi['model_visibility_gain']:.2f})",
        "sharded vs loop: max abs difference": diff if diff is not None else "not checked",
        "devices": len(jax.devices()),
    }
    return {"figure": config["output"], "key_numbers": key, **numbers}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "density_sweep"))["key_numbers"])
