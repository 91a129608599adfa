"""Autofocus of the world plane Z = z on the real F0 recording: the score curve, its peaks and the result.

F0 is airborne (world z down, cameras near z = -26 m, terrain near 0, crowns near -9 .. -13). The canopy's
sharpness dominates every absolute score, so the config scores planes relative to their neighbourhood
(`relative=True`, see peeropt._autofocus.search); the figure shows that curve with the plain one, the chosen plane's
integral, the canopy's (the plain score's maximum) and the other refined peaks.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.common import FIGURES, load_config, save_figure, save_json, shared_data  # noqa: E402

# Options passed to `autofocus` when the config has them (older configs lack the newer ones).
_OPTIONS = ("search", "near", "far", "measure", "min_coverage", "max_pixels", "detrend_px", "relative", "rule", "ratio",
            "peaks", "max_sweep", "polish")


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import time

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt import autofocus

    t0 = time.perf_counter()
    root = shared_data(config["recording"])
    if root is None:
        raise FileNotFoundError(f"the {config['recording']} recording is not in ../shared/data")
    rec = po.load_recording(root, fov_deg=config["fov_deg"], progress=True)
    view = int(config["view"])
    options = {k: config[k] for k in _OPTIONS if k in config}
    r = autofocus(rec, view, surface="world-plane", progress=True, **options)
    cam = rec.camera(view)
    R = np.asarray(cam.T_world_camera.rotation, np.float64)
    cz = float(cam.T_world_camera.translation[2])
    g = float(R[2, 2])
    to_z = lambda d: cz + g * np.asarray(d)  # noqa: E731  view-axis distance at the image centre -> world z
    z_sweep = to_z(r.sweep_distances)
    plain = np.asarray(r.sweep_plain_scores)
    i_plain = int(np.argmax(np.where(np.isfinite(plain), plain, -np.inf)))
    canopy_z = float(z_sweep[i_plain])  # the plain score's maximum: the crowns

    panels = [("chosen", r.surface, r.score)]
    panels.append(("canopy (plain max.)", po.Plane.world_z(canopy_z), float(plain[i_plain])))
    for k, p in enumerate(r.peaks):
        if k != r.chosen_peak:
            panels.append(("peak", p.surface, p.score))
    images = []
    for tag, surf, score in panels:
        out = po.integrate(rec, surf, view)
        images.append((tag, float(surf.offset), score, np.asarray(out.image[..., 0]), np.asarray(out.weight)))

    n_cols = 1 + len(images)
    fig = plt.figure(figsize=(3.6 * n_cols + 3.0, 4.2))
    grid = fig.add_gridspec(1, n_cols, width_ratios=[1.8] + [1.0] * (n_cols - 1), wspace=0.4)
    ax = fig.add_subplot(grid[0, 0])
    label = f"detrended {r.detrend_px:g} px" + (" / plain" if r.relative else "")
    ax.plot(z_sweep, r.sweep_scores, "-", lw=1.0, label=label)
    for p in r.peaks:
        ax.plot(float(p.surface.offset), p.score, "o", mfc="none", color="tab:orange")
    chosen = r.peaks[r.chosen_peak]
    ax.plot(float(chosen.surface.offset), chosen.score, "*", ms=14, color="tab:red", label="chosen")
    finite = r.sweep_scores[np.isfinite(r.sweep_scores)]
    if finite.size:
        lo = float(np.percentile(finite, 1))
        ax.set_ylim(min(lo, 0.0) * 1.2, 1.2 * max(float(finite.max()), chosen.score))
    ax.set_xlabel("world plane z (m; cameras near -26, terrain near 0)")
    ax.set_ylabel(f"{r.measure}: " + ("relative detrended score" if r.relative else "detrended score"))
    ax.legend(fontsize=7, loc="upper left")
    ax2 = ax.twinx()
    ax2.plot(z_sweep, plain, "-", lw=1.0, color="tab:gray", label="plain score")
    ax2.axvline(canopy_z, color="tab:gray", lw=0.6, ls=":")
    ax2.set_ylabel("plain score", color="tab:gray")
    ax2.legend(fontsize=7, loc="upper right")
    ax.set_title(f"F0 world-plane sweep ({len(r.sweep_distances)} planes)", fontsize=9)
    for k, (tag, z, score, img, w) in enumerate(images):
        a = fig.add_subplot(grid[0, k + 1])
        m = w >= 0.5 * w.max()
        lo, hi = np.percentile(img[m], [1, 99])
        a.imshow(np.where(m, img, lo), cmap="gray", vmin=lo, vmax=hi)
        a.set_title(f"{tag}: z = {z:.2f} m\nscore {score:.3g}", fontsize=9)
        a.axis("off")
    reason = r.reason if len(r.reason) < 170 else r.reason[:167] + "..."
    fig.suptitle(f"F0 autofocus ({len(rec)} images, view {view}): {reason}", fontsize=8)
    out_dir = Path(out_dir)
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)
    numbers = r.to_dict()
    numbers["world_z"] = float(r.surface.offset)
    numbers["peaks_world_z"] = [float(p.surface.offset) for p in r.peaks]
    numbers["plain_maximum_world_z"] = canopy_z
    numbers["sweep_world_z"] = [float(z) for z in z_sweep]
    numbers["config"] = dict(config)
    numbers["seconds_total"] = time.perf_counter() - t0
    save_json(numbers, out_dir / (Path(config["output"]).stem + ".json"))
    key = {"chosen world z (m)": numbers["world_z"], "peaks world z (m)": ", ".join(
        f"{z:.2f}" for z in numbers["peaks_world_z"]), "plain-score maximum world z (m)": canopy_z,
        "measure": r.measure, "relative": r.relative, "rule": r.rule, "sweep planes": len(r.sweep_distances),
        "evaluations": int(r.evaluations), "autofocus seconds": round(r.timings["total"], 1)}
    return {"figure": config["output"], "key_numbers": key, "world_z": numbers["world_z"], "measure": r.measure,
            "peaks_world_z": numbers["peaks_world_z"], "plain_maximum_world_z": canopy_z,
            "scores": [p.score for p in r.peaks], "reason": r.reason, "seconds": r.timings}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "autofocus_f0")))
