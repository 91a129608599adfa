"""Autofocus accuracy on procedural occluded scenes: fraction within the one-pixel depth of field, tilt and
radius errors, score curves with their peaks, accuracy against foliage density.

    .venv/bin/python experiments/autofocus_accuracy.py [CONFIG]   # default configs/experiments/autofocus.toml

Writes figures/<output>.png, .json (config, per-scene rows, summary) and .csv. Scenes come from
experiments/autofocus_scenes.py (exact ray casting), deterministic for the config's seed.
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_scenes import SceneSpec, render  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def scene_specs(config: dict) -> list[SceneSpec]:
    rng = np.random.default_rng(int(config["seed"]))
    u = lambda key: float(rng.uniform(*config[key]))  # noqa: E731
    n_img = lambda: int(rng.choice(config["images"]))  # noqa: E731
    common = dict(width=int(config["width"]), height=int(config["height"]), fov_deg=float(config["fov_deg"]))
    specs = []
    densities = np.linspace(*config["density"], max(int(config["planes"]), 1))
    for i in range(int(config["planes"])):
        specs.append(SceneSpec(kind="plane", distance=u("distance"), density=float(densities[i]),
                               aperture=u("aperture"), images=n_img(), seed=1000 + i, **common))
    t = float(config["tilt_max_deg"])
    for i in range(int(config["tilted"])):
        specs.append(SceneSpec(kind="tilted-plane", distance=u("distance"), tilt_x_deg=float(rng.uniform(-t, t)),
                               tilt_y_deg=float(rng.uniform(-t, t)), density=float(rng.uniform(0.1, 0.4)),
                               aperture=float(config["aperture_curved"]), images=n_img(), seed=2000 + i, **common))
    for i in range(int(config["cylinders"])):
        specs.append(SceneSpec(kind="cylinder", distance=u("distance"), radius=u("radius"),
                               density=float(rng.uniform(0.1, 0.4)), aperture=float(config["aperture_curved"]),
                               images=n_img(), seed=3000 + i, **common))
    return specs


def evaluate(spec: SceneSpec, config: dict) -> tuple[dict, object]:
    from peeropt import autofocus

    rec, truth = render(spec)
    near = float(config["near_factor"]) * float(config["distance"][0])
    far = float(config["far_factor"]) * float(config["distance"][1])
    t0 = time.perf_counter()
    # Optional extra autofocus options for the plane scenes (e.g. the relative score of the F0 config).
    extra = dict(config.get("plane_options", {})) if spec.kind == "plane" else {}
    r = autofocus(rec, surface=spec.kind, near=near, far=far, **extra)
    seconds = time.perf_counter() - t0
    f, a = truth["focal_px"], truth["aperture"]
    err_px = abs(1.0 / r.distance - 1.0 / spec.distance) * f * a if math.isfinite(r.distance) else float("inf")
    row = {"kind": spec.kind, "density": spec.density, "aperture": spec.aperture, "images": spec.images,
           "distance_true": spec.distance, "distance": r.distance, "error_px": err_px, "within_dof": err_px <= 1.0,
           "peaks": len(r.peaks), "evaluations": r.evaluations, "seconds": seconds,
           "tilt_x_err_deg": None, "tilt_y_err_deg": None, "radius": None, "radius_rel_err": None}
    if spec.kind == "tilted-plane":
        n = np.asarray(r.surface.normal, np.float64)
        n = n / np.linalg.norm(n)
        row["tilt_x_err_deg"] = math.degrees(math.asin(-n[1])) - spec.tilt_x_deg
        row["tilt_y_err_deg"] = math.degrees(math.atan2(n[0], n[2])) - spec.tilt_y_deg
    if spec.kind == "cylinder":
        row["radius"] = float(r.surface.radius)
        row["radius_rel_err"] = float(r.surface.radius) / spec.radius - 1.0
    return row, r


def run(config: dict, out_dir: Path = FIGURES, progress: bool = True) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    specs = scene_specs(config)
    rows, examples = [], []
    it = specs
    if progress:
        from tqdm import tqdm

        it = tqdm(specs, desc="autofocus scenes", unit="scene")
    for spec in it:
        row, r = evaluate(spec, config)
        rows.append(row)
        if spec.kind == "plane" and len(examples) < int(config["examples"]):
            examples.append((spec, r))
    planes = [r for r in rows if r["kind"] == "plane"]
    tilted = [r for r in rows if r["kind"] == "tilted-plane"]
    cyl = [r for r in rows if r["kind"] == "cylinder"]
    summary = {
        "plane_scenes": len(planes),
        "plane_within_dof": float(np.mean([r["within_dof"] for r in planes])) if planes else None,
        "all_within_dof": float(np.mean([r["within_dof"] for r in rows])) if rows else None,
        "median_error_px": float(np.median([r["error_px"] for r in rows])) if rows else None,
        "tilt_errors_deg": [[r["tilt_x_err_deg"], r["tilt_y_err_deg"]] for r in tilted],
        "tilt_within_2deg": float(np.mean([max(abs(r["tilt_x_err_deg"]), abs(r["tilt_y_err_deg"])) <= 2.0
                                           for r in tilted])) if tilted else None,
        "radius_rel_errors": [r["radius_rel_err"] for r in cyl],
        "radius_within_10pct": float(np.mean([abs(r["radius_rel_err"]) <= 0.1 for r in cyl])) if cyl else None,
        "median_seconds": float(np.median([r["seconds"] for r in rows[1:]] or [0.0])),
    }

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    ax = axes[0]
    for spec, r in examples:
        s = np.asarray(r.sweep_scores)
        line, = ax.plot(r.sweep_distances, s / max(np.max(s), 1e-12), lw=1.2,
                        label=f"D={spec.density:.2f}, A={spec.aperture * 100:.0f} cm, N={spec.images}")
        for p in r.peaks:
            ax.plot(p.distance, p.score / max(np.max(s), 1e-12), "o", color=line.get_color(), ms=5, mfc="none")
        ax.plot(r.distance, r.score / max(np.max(s), 1e-12), "*", color=line.get_color(), ms=12)
        ax.axvline(spec.distance, color=line.get_color(), ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("focal plane distance (m, log)")
    ax.set_ylabel("detrended score / sweep maximum")
    ax.set_title("sweep curves: o refined peaks, * chosen, dotted truth", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    d = np.array([r["density"] for r in planes])
    e = np.array([r["error_px"] for r in planes])
    ok = e <= 1.0
    ax.semilogy(d[ok], np.maximum(e[ok], 1e-3), "o", color="tab:green", label="within 1 px depth of field")
    ax.semilogy(d[~ok], np.maximum(e[~ok], 1e-3), "x", color="tab:red", label="outside")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlabel("foliage density D")
    ax.set_ylabel("|1/z - 1/z_true| f A (pixels)")
    frac = summary["plane_within_dof"]
    ax.set_title(f"plane targets: {0 if frac is None else frac * 100:.0f} % of {len(planes)} within the depth of "
                 "field", fontsize=9)
    ax.legend(fontsize=7)
    out_dir = Path(out_dir)
    name = config["output"]
    save_figure(fig, out_dir / f"{name}.png")
    plt.close(fig)
    save_json({"config": config, "summary": summary, "scenes": rows}, out_dir / f"{name}.json")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()))
    w.writeheader()
    w.writerows(rows)
    from peeropt import atomic_path

    with atomic_path(out_dir / f"{name}.csv", force=True) as tmp:
        tmp.write_text(buf.getvalue())
    key = {"plane scenes": summary["plane_scenes"],
           "planes within the 1-px depth of field": summary["plane_within_dof"],
           "median error (px)": summary["median_error_px"], "tilts within 2 deg": summary["tilt_within_2deg"],
           "radii within 10 %": summary["radius_within_10pct"]}
    return {**summary, "figure": f"{name}.png", "key_numbers": key}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "autofocus")))
