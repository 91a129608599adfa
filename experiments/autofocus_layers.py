"""The layers of one dense independent scene: the reference view, the consistency vote curve with its layers
(occluders and the target) against the truth, the sharpness search's curve, and the integrals on each layer.

    python experiments/autofocus_layers.py [CONFIG]   # default configs/experiments/autofocus_layers.toml
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_eval.generator import make_scene  # noqa: E402
from experiments.autofocus_eval.metrics import dof_error_px  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402

__all__ = ["run"]


def _grey(img) -> np.ndarray:
    a = np.asarray(img, np.float64)
    return a.mean(axis=-1) if a.ndim == 3 else a


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po

    seed, index = int(config["seed"]), int(config["index"])
    rec, truth = make_scene(seed, index)
    new = po.autofocus(rec)
    old = po.autofocus(rec, search="sharpness")
    f_a = truth["focal_px"] * truth["aperture"]
    err = {name: dof_error_px(r.distance, truth["distance"], truth["focal_px"], truth["aperture"])
           for name, r in (("layers", new), ("sharpness", old))}
    layers = list(new.layers)
    n_int = max(1, len(layers))
    fig = plt.figure(figsize=(4.0 * max(3, n_int), 7.2))
    grid = fig.add_gridspec(2, max(3, n_int))
    ax = fig.add_subplot(grid[0, 0])
    ax.imshow(_grey(rec.images[len(rec) // 2]), cmap="gray")
    ax.set(title=f"view (scene {seed}/{index}, density {truth['density']:.2f})", xticks=[], yticks=[])
    ax = fig.add_subplot(grid[0, 1:])
    disp = f_a / np.asarray(new.sweep_distances)
    ax.plot(disp, new.sweep_scores, color="C0", label="consistency vote (layers search)")
    for lay in layers:
        ax.axvline(lay.disparity_px, color="C2" if lay.role == "target" else "C3", lw=1.5, ls="-",
                   label=f"layer {lay.distance:.2f} m: {lay.role}")
    ax.axvline(truth["target_disparity_px"], color="k", ls="--", lw=1, label=f"true target {truth['distance']:.2f} m")
    for k, lay in enumerate(truth["layers"]):
        ax.axvline(f_a / lay["distance"], color="0.5", ls=":", lw=1, label="true occluders" if k == 0 else None)
    ax2 = ax.twinx()
    s_old = np.asarray(old.sweep_scores, np.float64)
    ok = np.isfinite(s_old)
    ax2.plot(f_a / np.asarray(old.sweep_distances)[ok], s_old[ok], color="C1", alpha=0.7,
             label="detrended sharpness (sharpness search)")
    ax2.axvline(f_a / old.distance, color="C1", ls="-.", lw=1)
    ax.set(xscale="log", xlabel="disparity across the aperture (px)", ylabel="mean vote",
           title=f"layers search {new.distance:.2f} m ({err['layers']:.2f} px off); sharpness search "
                 f"{old.distance:.2f} m ({err['sharpness']:.2f} px off)")
    ax2.set_ylabel("detrended sharpness")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    for k, lay in enumerate(layers):
        ax = fig.add_subplot(grid[1, k])
        out = po.integrate(rec, po.Plane.at_distance(lay.distance))
        ax.imshow(_grey(out.image), cmap="gray")
        ax.set(title=f"integral on the {lay.role} layer, {lay.distance:.2f} m", xticks=[], yticks=[])
    fig.tight_layout()
    name = config["output"]
    save_figure(fig, out_dir / f"{name}.png")
    plt.close(fig)
    numbers = {"true distance (m)": truth["distance"], "layers search (m)": new.distance,
               "layers search error (px)": err["layers"], "sharpness search (m)": old.distance,
               "sharpness search error (px)": err["sharpness"],
               "layers": [lay.to_dict() for lay in layers]}
    save_json({"config": config, "numbers": numbers, "reason": new.reason}, out_dir / f"{name}.json")
    key = {k: v for k, v in numbers.items() if k != "layers"}
    return {"figure": f"{name}.png", "key_numbers": key, **numbers}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "autofocus_layers"))["key_numbers"])
