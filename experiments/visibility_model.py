"""The statistical model of occlusion removal against Monte Carlo: visible fraction and its spread over D, N, A."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po

    s, zo, zf = config["occluder_size_m"], config["occluder_distance_m"], config["focal_distance_m"]
    pts, seed = int(config["points"]), int(config["seed"])
    rows = []

    def point(d, n, a):
        mc = po.monte_carlo_visibility(seed, d, n, a, s, zo, zf, points=pts)
        model = float(po.visibility_variance(d, n, a, s, zo, zf))
        exact = po.visibility_variance_boolean(d, n, a, s, zo, zf)
        row = {"density": d, "samples": n, "aperture_m": a, "mc_mean": mc["mean"], "model_mean": 1 - d,
               "mc_variance": mc["variance"], "model_variance": model, "boolean_variance": exact,
               "n_eff": float(po.effective_views(n, a, s, zo, zf)),
               "model_rel_error": model / max(mc["variance"], 1e-12) - 1}
        rows.append(row)
        return row

    a0, n0 = config["aperture_m"], int(config["samples"])
    sweeps = {
        "D": [point(d, n0, a0) for d in config["densities"]],
        "N": [point(config["density"], n, a0) for n in config["samples_list"]],
        "A": [point(config["density"], n0, a) for a in config["apertures_m"]],
    }
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, rs) in zip(axes, sweeps.items(), strict=True):
        x = [r[{"D": "density", "N": "samples", "A": "aperture_m"}[key]] for r in rs]
        ax.plot(x, [r["mc_variance"] for r in rs], "o", label="Monte Carlo")
        ax.plot(x, [r["model_variance"] for r in rs], "-", label="D(1-D)/N_eff")
        ax.plot(x, [r["boolean_variance"] for r in rs], "--", label="Boolean model (exact)")
        ax.set_xlabel({"D": "density D", "N": "views N", "A": "aperture A (m)"}[key])
        ax.set_ylabel("variance of visible fraction")
        if key == "N":
            ax.set_xscale("log")
        ax2 = ax.twinx()
        ax2.plot(x, [r["mc_mean"] for r in rs], "s", color="C3", ms=3)
        ax2.plot(x, [r["model_mean"] for r in rs], ":", color="C3")
        ax2.set_ylabel("mean visible fraction (red)", color="C3")
        ax.legend(fontsize=7)
    fig.suptitle(f"Occluder squares s = {s} m at {zo} m, target at {zf} m")
    out_dir = Path(out_dir)
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)
    errs = np.array([r["model_rel_error"] for r in rows])
    mean_err = max(abs(r["mc_mean"] - r["model_mean"]) for r in rows)
    worst = rows[int(np.argmax(np.abs(errs)))]
    key = {"max |model/MC - 1| of the variance": float(np.abs(errs).max()),
           "median |model/MC - 1|": float(np.median(np.abs(errs))),
           "max |mean - (1 - D)|": float(mean_err),
           "worst case (D, N, A)": [worst["density"], worst["samples"], worst["aperture_m"]]}
    data = {"rows": rows, "key_numbers": key}
    save_json(data, out_dir / (Path(config["output"]).stem + ".json"))
    return {"figure": config["output"], "key_numbers": key, **data}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "visibility_model"))["key_numbers"])
