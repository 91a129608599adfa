"""Figure 4: occlusion masking. The integral focused on the target without masks, with VDVI masks, with depth
masks and with the ground-truth masks, on an RGB and on a NIR rendering of the same scene (same leaves, same
motion). Both renderings get the camera noise `sensor_noise_std` (a fraction of full scale); without noise the
synthetic leaves are separated perfectly by VDVI and by ideal depth, and all three masks give the same integral.

- VDVI masks: `vdvi_alpha` of each RGB image through the ramp (T, LB, UB of the config). VDVI needs the red,
  green and blue bands: on the single-band NIR images it does not exist (the library raises MaskError, whose
  message the figure shows in that panel).
- Depth masks: `depth_alpha` of the rendered depth maps with Gaussian noise of `depth_noise_std_m` (a depth
  sensor beside the camera), the same for both renderings.
- Ground-truth masks: the renderer's occluder masks (alpha = 1 - mask).

SSIM / PSNR against the clean reference are measured on one pixel set for every panel of a row: non-sky
pixels seen by every view without masks and by at least half a view's weight under every mask.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402

METHODS = ("none", "vdvi", "depth", "ground_truth")
TITLES = {"none": "no masks", "vdvi": "VDVI masks", "depth": "depth masks", "ground_truth": "ground-truth masks"}


def _masks(rec, gt, config) -> tuple[dict, dict]:
    """Alpha (N, H, W) per method, or the reason the method cannot run on these images."""
    from peeropt import MaskError, depth_alpha, vdvi_alpha

    alphas, why = {"none": np.ones(gt.masks.shape, np.float32), "ground_truth": gt.alpha}, {}
    try:
        alphas["vdvi"] = np.asarray(vdvi_alpha(rec.images, *config["vdvi_ramp"]))
    except MaskError as exc:
        why["vdvi"] = str(exc)
    rng = np.random.default_rng(int(config["seed"]))
    depth = gt.depth + rng.normal(0.0, float(config["depth_noise_std_m"]), gt.depth.shape).astype(np.float32)
    depth = np.where(gt.depth > 0, np.maximum(depth, 1e-3), 0.0)  # no return stays no return (sky)
    alphas["depth"] = np.asarray(depth_alpha(depth, *config["depth_ramp"]))
    return alphas, why


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt import LABELS, simulate

    out_dir = Path(out_dir)
    n, aperture, size = qm.capture(config)
    base = qm.load_scene(config["scene"])
    base = base.replace(sensor=dataclasses.replace(base.sensor, noise_std=float(config["sensor_noise_std"])))
    rows, results, t_render = {}, {}, 0.0
    for bands in ("rgb", "nir"):
        t0 = time.perf_counter()
        rec, gt = simulate(base.replace(bands=bands), "horizontal", samples=n, aperture=aperture, size=size,
                           seed=int(config["seed"]))
        t_render += time.perf_counter() - t0
        alphas, why = _masks(rec, gt, config)
        plane = po.Plane.at_distance(float(gt.target_distance))
        outs = {}
        for m, a in alphas.items():
            o = po.integrate(rec, plane, gt.reference_camera, alpha=jnp.asarray(a, jnp.float32))
            outs[m] = (np.asarray(o.image), np.asarray(o.weight))
        evaluate = (gt.reference_labels != LABELS["sky"]) & (outs["none"][1] >= n - 1e-3)
        for m, (_, w) in outs.items():
            if m != "none":
                evaluate &= w >= 0.5
        full = gt.scene.sensor.full_scale
        scores = {}
        for m in METHODS:
            if m in outs:
                img = outs[m][0]
                alpha_centre = alphas[m][n // 2]
                occ = gt.masks[n // 2]
                scores[m] = {
                    "ssim": qm.ssim(img, gt.reference, evaluate, full),
                    "psnr_db": qm.psnr(img, gt.reference, evaluate, full),
                    # How well the mask separates occluders in the centre view (alpha < 0.5 = dropped).
                    "occluders_dropped": float(np.mean(alpha_centre[occ] < 0.5)) if occ.any() else 1.0,
                    "background_kept": float(np.mean(alpha_centre[~occ] >= 0.5)),
                }
            else:
                scores[m] = {"unavailable": why[m]}
        centre = rec.images[n // 2]
        scores["centre_image"] = {"ssim": qm.ssim(centre, gt.reference, evaluate, full),
                                  "psnr_db": qm.psnr(centre, gt.reference, evaluate, full)}
        rows[bands] = {"scores": scores, "evaluated_fraction": float(evaluate.mean()),
                       "density_measured": float(gt.calibration.density)}
        results[bands] = (centre, outs, alphas, why, gt, evaluate, full)

    fig, axes = plt.subplots(3, 5, figsize=(17, 9.6))
    for r, bands in enumerate(("rgb", "nir")):
        centre, outs, alphas, why, gt, evaluate, full = results[bands]
        sc = rows[bands]["scores"]
        label = {"rgb": "RGB", "nir": "NIR (one band)"}[bands]
        qm.show(axes[r, 0], centre, f"{label}: centre image\nSSIM {sc['centre_image']['ssim']:.3f}, "
                f"PSNR {sc['centre_image']['psnr_db']:.1f} dB", full)
        for c, m in enumerate(METHODS, start=1):
            ax = axes[r, c]
            if m in outs:
                img, w = outs[m]
                qm.show(ax, img, f"{label}: integral, {TITLES[m]}\nSSIM {sc[m]['ssim']:.3f}, "
                        f"PSNR {sc[m]['psnr_db']:.1f} dB", full, w >= 0.5)
            else:
                ax.set_facecolor("0.85")
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_title(f"{label}: integral, {TITLES[m]}", fontsize=8)
                ax.text(0.5, 0.5, "VDVI is impossible on a single-band\nNIR image: it needs the red, green\n"
                        "and blue bands.\n\npeeropt says:\n" + _wrap(why[m], 42), ha="center", va="center",
                        fontsize=8, transform=ax.transAxes, color="darkred")
    centre, outs, alphas, why, gt, evaluate, full = results["rgb"]
    qm.show(axes[2, 0], gt.reference, "clean reference (SSIM / PSNR target)", full)
    ax = axes[2, 1]
    leaf = gt.masks[n // 2]
    score = np.asarray(_vdvi(centre))
    nir = results["nir"][0][..., 0] / results["nir"][6]
    bins = np.linspace(-0.2, 1.0, 61)
    for values, name, style in ((score, "VDVI (RGB)", "-"), (nir, "NIR intensity / full scale", "--")):
        for sel, cls, colour in ((leaf, "leaves", "tab:green"), (~leaf, "background", "tab:gray")):
            ax.hist(values[sel], bins=bins, histtype="step", ls=style, color=colour, density=True,
                    label=f"{name}: {cls}")
    ax.axvline(config["vdvi_ramp"][0], color="tab:red", lw=1, label="VDVI threshold T")
    ax.set_title("centre view: leaves against background", fontsize=8)
    ax.set_xlabel("value", fontsize=8)
    ax.set_yticks([])
    ax.set_ylim(top=ax.get_ylim()[1] * 1.9)
    ax.set_box_aspect(centre.shape[0] / centre.shape[1])
    ax.legend(fontsize=5.5, loc="upper right", framealpha=0.8)
    for c, m in enumerate(METHODS[1:], start=2):
        ax = axes[2, c]
        ax.imshow(alphas[m][len(alphas[m]) // 2], cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        sc = rows["rgb"]["scores"][m]
        note = f"\noccluders dropped {sc['occluders_dropped']:.1%}, background kept {sc['background_kept']:.1%}"
        src = {"vdvi": " (from RGB)", "depth": " (noisy depth, both rows)", "ground_truth": " (both rows)"}[m]
        ax.set_title(f"centre-view alpha, {TITLES[m]}{src}{note}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"Occlusion masking on '{base.name}' (D = {rows['rgb']['density_measured']:.2f}, {n} views over "
                 f"{aperture:g} m, focused on the target at {gt.target_distance:g} m; alpha 1 = kept, 0 = dropped; "
                 f"uncovered pixels black)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)

    numbers = {"config": config, "render_seconds": t_render, "rows": rows}
    save_json(numbers, out_dir / (Path(config["output"]).stem + ".json"))
    rgb, nir = rows["rgb"]["scores"], rows["nir"]["scores"]
    key = {f"SSIM RGB {m}": rgb[m]["ssim"] for m in METHODS}
    key.update({f"SSIM NIR {m}": nir[m].get("ssim", "impossible") for m in METHODS})
    key["SSIM RGB centre image"] = rgb["centre_image"]["ssim"]
    return {"figure": config["output"], "key_numbers": key, **numbers}


def _vdvi(image):
    from peeropt import vdvi

    return vdvi(image)


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "masking"))["key_numbers"])
