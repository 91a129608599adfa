"""Figure: the scene configs. Per scene, the centre image, the integral focused on the target (a plane at the
target distance, seen from the centre camera) and the clean reference, with SSIM / PSNR against the reference.

Quality is measured on the pixels that see something other than sky in the reference and that every view
covers in the integral (`experiments.metrics`: SSIM on the mask eroded by the window radius).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt import LABELS, simulate

    out_dir = Path(out_dir)
    n, aperture, size = qm.capture(config)
    names = list(config["scenes"])
    rows, panels = {}, {}
    t_start = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        rec, gt = simulate(qm.load_scene(name), config["motion"], samples=n, aperture=aperture, size=size)
        focused = po.integrate(rec, po.Plane.at_distance(gt.target_distance), gt.reference_camera)
        image, weight = np.asarray(focused.image), np.asarray(focused.weight)
        evaluate = (gt.reference_labels != LABELS["sky"]) & (weight >= len(rec) - 1e-3)
        full = gt.scene.sensor.full_scale
        centre = rec.images[len(rec) // 2]
        row = {
            "target_distance_m": gt.target_distance,
            "target_kind": gt.scene.target.kind,
            "bands": gt.scene.bands,
            "density_requested": None if gt.scene.foliage is None else gt.scene.foliage.density,
            "density_measured": gt.calibration.density,
            "fence_fraction": gt.calibration.fence_fraction,
            "leaf_probability": gt.calibration.probability,
            "ssim_centre": qm.ssim(centre, gt.reference, evaluate, full),
            "ssim_integral": qm.ssim(image, gt.reference, evaluate, full),
            "psnr_centre_db": qm.psnr(centre, gt.reference, evaluate, full),
            "psnr_integral_db": qm.psnr(image, gt.reference, evaluate, full),
            "evaluated_fraction": float(evaluate.mean()),
            "seconds": time.perf_counter() - t0,
        }
        row["ssim_gain"] = row["ssim_integral"] - row["ssim_centre"]
        rows[name] = row
        panels[name] = (centre, image, weight >= 0.5, gt.reference, full)

    fig, axes = plt.subplots(len(names), 3, figsize=(10.5, 2.75 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        centre, image, covered, ref, full = panels[name]
        row = rows[name]
        dens = "" if row["density_requested"] is None else f", D = {row['density_measured']:.2f}"
        qm.show(axes[r, 0], centre, f"{name}{dens}\ncentre image: SSIM {row['ssim_centre']:.3f}", full)
        qm.show(axes[r, 1], image, f"focused at {row['target_distance_m']:g} m: SSIM {row['ssim_integral']:.3f}\n"
                f"({n} views, A = {aperture:g} m, {config['motion']})", full, covered)
        qm.show(axes[r, 2], ref, f"clean reference ({row['bands']})", full)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / str(config["output"])
    save_figure(fig, png)
    plt.close(fig)
    result = {
        "figure": png.name,
        "config": config,
        "scenes": rows,
        "seconds": time.perf_counter() - t_start,
        "key_numbers": {f"{k} SSIM centre -> focused": f"{v['ssim_centre']:.3f} -> {v['ssim_integral']:.3f}"
                        for k, v in rows.items()},
    }
    save_json(result, png.with_suffix(".json"))
    return result


if __name__ == "__main__":
    cfg = load_config(sys.argv[1] if len(sys.argv) > 1 else "scenes")
    out = run(cfg, Path(sys.argv[2]) if len(sys.argv) > 2 else FIGURES)
    for k, v in out["scenes"].items():
        print(f"{k:28s} D {v['density_measured']:.3f}  SSIM {v['ssim_centre']:.3f} -> {v['ssim_integral']:.3f}  "
              f"PSNR {v['psnr_centre_db']:.1f} -> {v['psnr_integral_db']:.1f} dB  ({v['seconds']:.1f} s)")
    print(f"total {out['seconds']:.1f} s")
