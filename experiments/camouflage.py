"""Figure 8: camouflage breaking. A car painted with the pattern of the wall behind it (same colours, scale in
the image and noise statistics) is hard to tell from the wall in one view (only the pattern's breaks along its
outline give it away, and leaves hide many of them), and in the clean reference too; the integral focused on
the car keeps its texture sharp while the wall 3 m behind and the leaves in front blur, so the car stands out.

Contrast of the target against the background: camouflage defeats colour, so the measure is texture. The edge
energy E of an image is the mean Sobel gradient magnitude of its grey level (mean of the bands) over a region;
the regions are the car and the wall in the reference labels, each eroded by `region_margin_px` so that the
outline itself is not counted. The edge contrast is (E_car - E_wall) / (E_car + E_wall): 0 when the car's
texture is indistinguishable from the wall's, up to 1 when only the car has edges. The colour contrast
|mean_car - mean_wall| / mean_wall (grey level) is reported beside it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def edge_map(image: np.ndarray) -> np.ndarray:
    """Sobel gradient magnitude (H, W) of the grey level of an image (H, W, C)."""
    import cv2

    grey = np.asarray(image, np.float32).mean(axis=-1)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    return np.hypot(gx, gy)


def contrasts(image: np.ndarray, target: np.ndarray, background: np.ndarray) -> dict:
    """Edge energies, edge contrast and colour contrast of a target region against a background region."""
    e = edge_map(image)
    grey = np.asarray(image, np.float64).mean(axis=-1)
    e_t, e_b = float(e[target].mean()), float(e[background].mean())
    m_t, m_b = float(grey[target].mean()), float(grey[background].mean())
    return {"edge_energy_target": e_t, "edge_energy_background": e_b,
            "edge_contrast": (e_t - e_b) / max(e_t + e_b, 1e-12), "colour_contrast": abs(m_t - m_b) / max(m_b, 1e-12)}


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt import LABELS

    out_dir = Path(out_dir)
    n, aperture, size = qm.capture(config)
    scene, rec, gt, render_s = qm.render_config_scene(config)
    focus = float(gt.target_distance)
    out = po.integrate(rec, po.Plane.at_distance(focus), gt.reference_camera)
    integral, weight = np.asarray(out.image), np.asarray(out.weight)

    covered = weight >= float(config["min_coverage"]) * n - 1e-3
    margin = int(config["region_margin_px"])
    labels = gt.reference_labels
    target = qm.erode((labels == LABELS["target"]) & covered, margin)
    background = qm.erode((labels == LABELS["backdrop"]) & covered, margin)
    full = scene.sensor.full_scale
    centre = rec.images[n // 2]
    panels = {"centre image": centre, f"integral at {focus:g} m": integral, "clean reference": gt.reference}
    scores = {}
    for name, img in panels.items():
        scores[name] = {"ssim": qm.ssim(img, gt.reference, covered, full) if name != "clean reference" else 1.0,
                        "psnr_db": qm.psnr(img, gt.reference, covered, full) if name != "clean reference" else None,
                        **contrasts(img, target, background)}

    fig, axes = plt.subplots(2, 4, figsize=(16, 7.8))
    edges = {name: edge_map(img) for name, img in panels.items()}
    for c, (name, img) in enumerate(panels.items()):
        s = scores[name]
        quality = "" if name == "clean reference" else f"SSIM {s['ssim']:.3f}, PSNR {s['psnr_db']:.1f} dB"
        qm.show(axes[0, c], img, f"{name}\n{quality}", full, covered if c == 1 else None)
        ax = axes[1, c]
        top = np.percentile(edges[name][covered], 99)
        ax.imshow(np.where(covered, edges[name], 0.0), cmap="magma", vmin=0, vmax=top, interpolation="nearest")
        ax.set_title(f"Sobel magnitude (to its 99th percentile), {name}\nedge contrast car vs wall "
                     f"{s['edge_contrast']:+.3f}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    regions = np.zeros(labels.shape + (3,))
    regions[target] = (0.85, 0.2, 0.2)
    regions[background] = (0.3, 0.3, 0.3)
    regions[(labels == LABELS["target"]) & ~target] = (1.0, 0.75, 0.75)
    axes[0, 3].imshow(regions, interpolation="nearest")
    axes[0, 3].set_title(f"evaluated regions: car (red), wall (grey)\neroded by {margin} px from the outline "
                         "(pink)", fontsize=8)
    axes[0, 3].set_xticks([])
    axes[0, 3].set_yticks([])
    ax = axes[1, 3]
    names = list(panels)
    x = np.arange(len(names))
    ax.bar(x - 0.2, [scores[k]["edge_contrast"] for k in names], 0.4, label="edge contrast (texture)")
    ax.bar(x + 0.2, [scores[k]["colour_contrast"] for k in names], 0.4, label="colour contrast (grey level)")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(x, ["centre", "integral", "reference"], fontsize=8)
    ax.set_title("car against wall", fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="y")
    fol = scene.foliage
    fig.suptitle(f"Camouflage breaking on '{scene.name}': camouflaged car at {focus:g} m before a wall at "
                 f"{scene.backdrop.distance_m:g} m painted alike, leaves {fol.near_m:g}-{fol.far_m:g} m "
                 f"(D = {gt.calibration.density:.2f}); {n} views over {aperture:g} m", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)

    numbers = {"config": config, "render_seconds": render_s, "density_measured": float(gt.calibration.density),
               "target_pixels": int(target.sum()), "background_pixels": int(background.sum()), "scores": scores}
    save_json(numbers, out_dir / (Path(config["output"]).stem + ".json"))
    c, i = scores["centre image"], scores[f"integral at {focus:g} m"]
    key = {"SSIM centre / integral": f"{c['ssim']:.3f} / {i['ssim']:.3f}",
           "PSNR centre / integral (dB)": f"{c['psnr_db']:.1f} / {i['psnr_db']:.1f}",
           "edge contrast centre / integral / reference": f"{c['edge_contrast']:+.3f} / {i['edge_contrast']:+.3f} / "
                                                          f"{scores['clean reference']['edge_contrast']:+.3f}",
           "colour contrast reference": scores["clean reference"]["colour_contrast"]}
    return {"figure": config["output"], "key_numbers": key, **numbers}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "camouflage"))["key_numbers"])
