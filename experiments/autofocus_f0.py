"""Autofocus of the world plane Z = z on the real F0 recording: the score curve, its peaks and the result."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.common import FIGURES, load_config, save_figure, save_json, shared_data  # noqa: E402


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt._autofocus import autofocus, result_to_dict

    root = shared_data(config["recording"])
    if root is None:
        raise FileNotFoundError(f"the {config['recording']} recording is not in ../shared/data")
    rec = po.load_recording(root, fov_deg=config["fov_deg"], progress=True)
    view = int(config["view"])
    r = autofocus(rec, view, surface="world-plane", near=config["near"], far=config["far"],
                  measure=config["measure"], min_coverage=config["min_coverage"], max_pixels=config["max_pixels"],
                  progress=True)
    cam = rec.camera(view)
    R = np.asarray(cam.T_world_camera.rotation, np.float64)
    cz = float(cam.T_world_camera.translation[2])
    g = float(R[2, 2])
    to_z = lambda d: cz + g * np.asarray(d)  # noqa: E731  view-axis distance at the image centre -> world z
    chosen = r.peaks[r.chosen_peak]
    panels = []
    for p in r.peaks:
        out = po.integrate(rec, p.surface, view)
        panels.append((p, np.asarray(out.image[..., 0]), np.asarray(out.weight)))
    fig = plt.figure(figsize=(4.2 * (len(panels) + 1), 4.4))
    ax = fig.add_subplot(1, len(panels) + 1, 1)
    ax.plot(to_z(r.sweep_distances), r.sweep_scores, "-", lw=1.2, label=f"detrended ({r.detrend_px:g} px)")
    for p in r.peaks:
        ax.plot(float(p.surface.offset), p.score, "o", mfc="none", color="tab:orange")
    ax.plot(float(chosen.surface.offset), chosen.score, "*", ms=14, color="tab:red", label="chosen")
    ax.set_xlabel("world plane z (m; cameras near -26, terrain near 0)")
    ax.set_ylabel(f"{r.measure} (coverage-corrected, detrended)")
    ax2 = ax.twinx()
    ax2.plot(to_z(r.sweep_distances), r.sweep_plain_scores, "-", lw=1.0, color="tab:gray", label="plain")
    ax2.set_ylabel("plain score", color="tab:gray")
    ax2.legend(fontsize=8, loc="lower right")
    ax.set_title("F0 world-plane sweep", fontsize=9)
    ax.legend(fontsize=8)
    for k, (p, img, w) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels) + 1, k + 2)
        m = w >= 0.5 * w.max()
        lo, hi = np.percentile(img[m], [1, 99])
        ax.imshow(np.where(m, img, lo), cmap="gray", vmin=lo, vmax=hi)
        tag = "chosen" if p is chosen else "peak"
        ax.set_title(f"{tag}: z = {float(p.surface.offset):.2f} m, score {p.score:.3g}", fontsize=9)
        ax.axis("off")
    fig.suptitle(f"F0 autofocus ({len(rec)} images): {r.reason}", fontsize=8)
    out_dir = Path(out_dir)
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)
    numbers = result_to_dict(r)
    numbers["world_z"] = float(r.surface.offset)
    numbers["peaks_world_z"] = [float(p.surface.offset) for p in r.peaks]
    save_json(numbers, out_dir / (Path(config["output"]).stem + ".json"))
    key = {"chosen world z (m)": numbers["world_z"], "peaks world z (m)": ", ".join(
        f"{z:.2f}" for z in numbers["peaks_world_z"]), "measure": r.measure, "evaluations": int(r.evaluations)}
    return {"figure": config["output"], "key_numbers": key, "world_z": numbers["world_z"], "measure": r.measure,
            "peaks_world_z": numbers["peaks_world_z"],
            "scores": [p.score for p in r.peaks], "reason": r.reason, "seconds": r.timings}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "autofocus_f0")))
