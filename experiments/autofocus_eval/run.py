"""Autofocus against the independent evaluation scenes: fraction within the one-pixel depth of field, overall
and by density, occluder distance ratio, band, texture, image-fixed content and size; one line per variant.

    python -m experiments.autofocus_eval.run [CONFIG]   # default configs/experiments/autofocus_eval.toml

Config keys: `seed` (the scene set), `scenes` (how many), `start` (first index, default 0), `overrides`
(make_scene knobs applied to every scene, e.g. a small size), `variants` (a list of {name, options}: keyword
options of `peeropt.autofocus`; default one variant "default" with none, the plain default call), `output`.
Writes figures/<output>.json (config, summary, per-scene rows), .csv (a row per scene and variant) and .png.
The criterion is `metrics.dof_error_px` (docs/autofocus_eval.md).
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.autofocus_eval.generator import make_scene  # noqa: E402
from experiments.autofocus_eval.metrics import dof_error_px, within_dof  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402

__all__ = ["run", "scene_row", "evaluate", "summarize", "BINS"]

# Bin edges of the summary (and the figure's x axes).
BINS = {
    "density": [0.0, 0.2, 0.35, 0.5, 0.65, 1.0],
    "ratio_main": [0.0, 0.15, 0.3, 0.45, 0.6, 0.75],
    "ratio_far": [0.0, 0.15, 0.3, 0.45, 0.6, 0.75],
    "pixels": [0, 20000, 70000, 300000],
}
CATEGORIES = ("band", "texture", "texture_kind", "stamp", "image_fixed_any", "n_layers", "layout")


def variants_of(config: dict) -> list[dict]:
    """The option sets to evaluate: the config's `variants`, or the plain default call."""
    out = [{"name": str(v["name"]), "options": dict(v.get("options", {})), "masks": v.get("masks")}
           for v in config.get("variants", [])]
    for v in out:
        if v["masks"] not in (None, "truth"):
            raise ValueError(f"variant {v['name']!r}: masks must be \"truth\" or absent, not {v['masks']!r}")
    return out or [{"name": "default", "options": {}, "masks": None}]


def scene_row(truth: dict) -> dict:
    """The scene's knobs, realised densities and truth as a flat row."""
    p, layers = truth["params"], truth["layers"]
    dens = [lay["density"] for lay in layers]
    main = layers[int(np.argmax(dens))] if layers else None
    return {
        "seed": truth["seed"], "index": truth["index"], "width": p["width"], "height": p["height"],
        "pixels": p["width"] * p["height"], "fov_deg": p["fov_deg"], "views": p["views"], "layout": p["layout"],
        "aperture": truth["aperture"], "focal_px": truth["focal_px"],
        "target_disparity_px": truth["target_disparity_px"], "distance_true": truth["distance"],
        "tilt_x_deg": math.degrees(p["tilt_x"]), "tilt_y_deg": math.degrees(p["tilt_y"]), "band": truth["band"],
        "texture": truth["texture"], "texture_kind": truth["texture_kind"], "n_layers": p["n_layers"],
        "density_requested": truth["density_requested"], "density": truth["density"],
        "layer_distances": [lay["distance"] for lay in layers], "layer_ratios": [lay["ratio"] for lay in layers],
        "layer_densities": dens, "layer_kinds": [lay["kind"] for lay in layers],
        "layer_green": [lay["green"] for lay in layers],
        "layer_planes": [len(lay["plane_distances"]) for lay in layers],
        "ratio_near": min(lay["ratio"] for lay in layers) if layers else None,
        "ratio_far": max(lay["ratio"] for lay in layers) if layers else None,
        "ratio_main": main["ratio"] if main else None,
        "image_fixed": "+".join(truth["image_fixed"]), "image_fixed_any": bool(truth["image_fixed"]),
        "stamp": truth["stamp"], "noise": truth["noise"], "target_detail_snr": truth["target_detail_snr"],
        "shading": p["shading"], "exposure_jitter": p["exposure_jitter"],
    }


def _closest(distance: float, truth: dict) -> str:
    """Which scene layer the found distance is nearest to, in pixels of disparity: "target" or "occluder k"
    (k = 0 the nearest layer; a slab counts by its nearest plane)."""
    f, a = truth["focal_px"], truth["aperture"]
    cands = [("target", truth["distance"])]
    for k, lay in enumerate(truth["layers"]):
        cands += [(f"occluder {k}", z) for z in lay["plane_distances"]]
    errs = [dof_error_px(distance, z, f, a) for _, z in cands]
    return cands[int(np.argmin(errs))][0] if np.isfinite(min(errs)) else "none"


def _layers_of(result):
    layers = getattr(result, "layers", None)
    if layers is None:
        return None
    if hasattr(layers, "to_dict"):
        return layers.to_dict()
    return [lay.to_dict() if hasattr(lay, "to_dict") else lay for lay in layers]


def evaluate(rec, truth: dict, options: dict, masks: str | None = None) -> dict:
    """`peeropt.autofocus(rec, **options)` scored against the truth; `masks="truth"` gives the recording the
    ground-truth occluder masks first (an upper bound, not a method)."""
    from peeropt import autofocus

    if masks == "truth":
        rec = rec.with_masks(truth["alpha"])
    t0 = time.perf_counter()
    try:
        r = autofocus(rec, **options)
    except Exception as exc:  # noqa: BLE001 - a failure is a result of the evaluation
        return {"distance": None, "error_px": math.inf, "within_dof": False, "closest": "none", "peaks": [],
                "peak_scores": [], "chosen_peak": None, "reason": None, "seconds": time.perf_counter() - t0,
                "layers": None, "error": f"{type(exc).__name__}: {exc}", "warnings": []}
    seconds = time.perf_counter() - t0
    err = dof_error_px(r.distance, truth["distance"], truth["focal_px"], truth["aperture"])
    return {"distance": float(r.distance), "error_px": err, "within_dof": within_dof(err),
            "closest": _closest(r.distance, truth), "peaks": [float(p.distance) for p in r.peaks],
            "peak_scores": [float(p.score) for p in r.peaks], "chosen_peak": int(r.chosen_peak),
            "reason": str(r.reason), "seconds": seconds, "layers": _layers_of(r), "error": None,
            "warnings": list(r.warnings)}


def _binned(rows: list[dict], name: str, key: str) -> list[dict]:
    edges = BINS[key]
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = [r for r in rows if r[key] is not None and lo <= r[key] < hi]
        out.append({"bin": [lo, hi], "n": len(sel),
                    "within_dof": float(np.mean([r["results"][name]["within_dof"] for r in sel])) if sel else None})
    return out


def _by_category(rows: list[dict], name: str, key: str) -> dict:
    out = {}
    for value in sorted({str(r[key]) for r in rows}):
        sel = [r for r in rows if str(r[key]) == value]
        out[value] = {"n": len(sel), "within_dof": float(np.mean([r["results"][name]["within_dof"] for r in sel]))}
    return out


def _warned(res: list[dict], flagged: bool) -> dict:
    sel = [x for x in res if bool(x.get("warnings")) == flagged]
    return {"n": len(sel), "within_dof": int(sum(x["within_dof"] for x in sel))}


def summarize(rows: list[dict], variants: list[dict]) -> dict:
    """Per variant: the fraction within the depth of field overall, by bins and by category."""
    summary = {}
    for v in variants:
        name = v["name"]
        res = [r["results"][name] for r in rows]
        closest = [x["closest"] for x in res]
        summary[name] = {
            "scenes": len(rows), "within_dof": float(np.mean([x["within_dof"] for x in res])),
            "median_error_px": float(np.median([x["error_px"] for x in res])),
            "on_an_occluder": float(np.mean([c.startswith("occluder") for c in closest])),
            "errors": int(sum(x["error"] is not None for x in res)),
            "median_seconds": float(np.median([x["seconds"] for x in res])),
            # the results that flag themselves (`AutofocusResult.warnings`) and how often each group is right
            "warned": _warned(res, True), "unwarned": _warned(res, False),
            "by": {**{k: _binned(rows, name, k) for k in BINS}, **{k: _by_category(rows, name, k) for k in CATEGORIES}},
        }
    return summary


def _figure(rows: list[dict], summary: dict, variants: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, key, label in ((axes[0], "density", "realised occluder density in the reference view"),
                           (axes[1], "ratio_main", "densest occluder layer's distance / target distance")):
        for v in variants:
            b = summary[v["name"]]["by"][key]
            x = [0.5 * (e["bin"][0] + e["bin"][1]) for e in b if e["n"]]
            y = [e["within_dof"] for e in b if e["n"]]
            ax.plot(x, y, "o-", label=f"{v['name']} ({summary[v['name']]['within_dof'] * 100:.0f} % overall)")
        counts = [e["n"] for e in summary[variants[0]["name"]]["by"][key]]
        ax.set_title(f"{label}\n(scenes per bin: {counts})", fontsize=9)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction within the 1-px depth of field")
        ax.set_ylim(-0.03, 1.03)
        ax.legend(fontsize=8)
    ax = axes[2]
    groups = [("band", k) for k in ("grey", "rgb", "thermal")] + [("texture_kind", k) for k in ("hard", "smooth")] \
        + [("image_fixed_any", "True"), ("image_fixed_any", "False")]
    width = 0.8 / len(variants)
    for j, v in enumerate(variants):
        by = summary[v["name"]]["by"]
        vals = [by[g].get(k, {}).get("within_dof") or 0.0 for g, k in groups]
        ax.bar(np.arange(len(groups)) + j * width, vals, width, label=v["name"])
    ax.set_xticks(np.arange(len(groups)) + 0.4 - width / 2)
    ax.set_xticklabels([{"True": "fixed content", "False": "none fixed"}.get(k, k) for _, k in groups], fontsize=8,
                       rotation=30, ha="right")
    ax.set_ylim(0, 1.03)
    ax.set_title("by band, texture and image-fixed content", fontsize=9)
    ax.legend(fontsize=8)
    fig.suptitle(f"autofocus on {len(rows)} independent scenes (seed {rows[0]['seed']})", fontsize=10, y=1.04)
    save_figure(fig, path)
    plt.close(fig)


def _write_csv(rows: list[dict], variants: list[dict], path: Path) -> None:
    from peeropt import atomic_path

    flat = []
    for r in rows:
        base = {k: (json.dumps(v) if isinstance(v, list) else v) for k, v in r.items() if k != "results"}
        for v in variants:
            res = {k: (json.dumps(x) if isinstance(x, (list, dict)) else x) for k, x in r["results"][v["name"]].items()}
            flat.append({**base, "variant": v["name"], **res})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(flat[0].keys()))
    w.writeheader()
    w.writerows(flat)
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(buf.getvalue())


def run(config: dict, out_dir: Path = FIGURES, progress: bool = True) -> dict:
    seed, start, n = int(config["seed"]), int(config.get("start", 0)), int(config["scenes"])
    overrides = dict(config.get("overrides", {}))
    variants = variants_of(config)
    indices = range(start, start + n)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"autofocus_eval seed {seed}", unit="scene")
    rows = []
    for i in indices:
        t0 = time.perf_counter()
        rec, truth = make_scene(seed, i, **overrides)
        row = {**scene_row(truth), "render_seconds": time.perf_counter() - t0, "results": {}}
        for v in variants:
            row["results"][v["name"]] = evaluate(rec, truth, v["options"], v["masks"])
        rows.append(row)
    summary = summarize(rows, variants)
    out_dir, name = Path(out_dir), config["output"]
    _figure(rows, summary, variants, out_dir / f"{name}.png")
    save_json(_jsonable({"config": config, "summary": summary, "scenes": rows}), out_dir / f"{name}.json")
    _write_csv(rows, variants, out_dir / f"{name}.csv")
    key = {}
    for v in variants:
        s = summary[v["name"]]
        key[f"{v['name']}: within the 1-px depth of field"] = s["within_dof"]
        key[f"{v['name']}: on an occluder layer"] = s["on_an_occluder"]
        key[f"{v['name']}: median error (px)"] = s["median_error_px"]
        w, u = s["warned"], s["unwarned"]
        key[f"{v['name']}: right when flagged / unflagged"] = (
            f"{w['within_dof']} of {w['n']} / {u['within_dof']} of {u['n']}")
    key["scenes"] = len(rows)
    return {"summary": summary, "figure": f"{name}.png", "key_numbers": key}


def _jsonable(x):
    """Non-finite floats become null (strict JSON)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    return x


if __name__ == "__main__":
    out = run(load_config(sys.argv[1] if len(sys.argv) > 1 else "autofocus_eval"))
    print(json.dumps(_jsonable(out["key_numbers"]), indent=2))
