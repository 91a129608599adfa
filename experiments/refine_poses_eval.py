"""Pose refinement on the independent evaluation scenes (`experiments/autofocus_eval/generator.py`).

The simulated runs of `experiments/refine_poses.py` come from peeropt's own renderer, whose foliage is green and
whose target is the renderer's texture: a refinement tuned there may not carry over. This experiment refines the
poses of scenes from the independent generator instead (1-3 occluder layers of leaves, branches or blobs, green or
not; grey, RGB and thermal-like bands; textures with hard edges and smooth ones; some with a burnt-in stamp), with
nothing tuned on them.

Per scene (`seed`, indices `start` .. `start + scenes - 1`): every pose but the reference view's is perturbed by
Gaussian noise and refined on the true target plane (world frame), once per entry of `masks`. The noise is set in
pixels, because the scenes' targets lie 2-30 m away behind apertures of 10-90 cm, so that one noise in metres would
be invisible in some scenes and huge in others: translation sigma `translation_noise_px` x d / f per axis (d the
target's distance, f the focal length in pixels: the shift it makes on the target) and rotation sigma
`rotation_noise_deg`, both spread evenly over the scenes; the bounds are `bound_ratio` x the largest sigma
(translation) and `max_rotation_deg`. Mask modes:

- "truth": the generator's per-view visibility of the target as the masks (the bound: occluders known exactly);
- "vdvi": VDVI masks from the images (`peeropt.vdvi_alpha` with the demo's ramp; RGB scenes only, the others
  are skipped for it: a vegetation index needs colour);
- "none": no masks, the default options (each view pixel at its own depth, `depth="auto"`).

Measured per image and summarised per scene: the **alignment error**, the RMS over a 16 x 12 grid of the view's
pixels of the distance (px) between where each image sees the target point under its estimated pose and under its
true one (what the integral's sharpness depends on); the RMS translation error (m; along the view axis a camera's
error barely moves the image, so it can stay large where the alignment is exact) and the mean rotation error; the
SSIM of the plain (unmasked) integral against the integral with the true poses, on the pixels every view covers.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, save_figure, save_json  # noqa: E402
from experiments.refine_poses import _errors, _integral, _perturb  # noqa: E402

MASK_MODES = ("truth", "vdvi", "none")
MODE_LABELS = {"truth": "true masks", "vdvi": "VDVI masks", "none": "no masks (default)"}


def _grey(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image, np.float64)
    return a.mean(axis=-1) if a.ndim == 3 else a


def _start(rec, truth: dict, mode: str):
    """The perturbed recording with the masks of `mode`; None when the mode does not apply (VDVI on grey). "vdvi"
    and "none" are those of the simulated experiment (`refine_poses._start`)."""
    from experiments import refine_poses

    if mode == "truth":
        return rec.with_masks(np.asarray(truth["alpha"], np.float32))
    if mode == "vdvi" and (rec.images.ndim != 4 or rec.images.shape[-1] != 3):
        return None
    if mode in ("vdvi", "none"):
        return refine_poses._start(rec, mode)
    raise ValueError(f"masks: unknown mode {mode!r}; expected one of {', '.join(MASK_MODES)}")


def alignment_px(rec, truth_rec, view: int, plane_world: dict, grid: tuple[int, int] = (16, 12)) -> float:
    """The RMS over every image but `view` and a `grid` of the view's pixels of the distance (px) between the
    projections of the view ray's point on the world plane `plane_world` ({"normal", "offset"}) under the poses of
    `rec` and of `truth_rec` (the true view pose casts the rays)."""
    fx, fy, cx, cy = (np.asarray(getattr(truth_rec, k), np.float64) for k in ("fx", "fy", "cx", "cy"))
    u, v = np.meshgrid(np.linspace(0.5, truth_rec.width - 0.5, grid[0]), np.linspace(0.5, truth_rec.height - 0.5,
                                                                                         grid[1]))
    d_cam = np.stack([(u - cx[view]) / fx[view], (v - cy[view]) / fy[view], np.ones_like(u)], -1).reshape(-1, 3)
    R_v, c_v = np.asarray(truth_rec.rotation[view], np.float64), np.asarray(truth_rec.translation[view], np.float64)
    d_w = d_cam @ R_v.T
    n, off = np.asarray(plane_world["normal"], np.float64), float(plane_world["offset"])
    X = c_v + d_w * ((off - n @ c_v) / (d_w @ n))[:, None]

    def pixels(r, i):
        p = (X - np.asarray(r.translation[i], np.float64)) @ np.asarray(r.rotation[i], np.float64)
        return np.stack([fx[i] * p[:, 0] / p[:, 2] + cx[i], fy[i] * p[:, 1] / p[:, 2] + cy[i]], -1)

    err = [np.sum((pixels(rec, i) - pixels(truth_rec, i)) ** 2, axis=1) for i in range(len(rec)) if i != view]
    return float(np.sqrt(np.mean(np.concatenate(err))))


def _scene_run(config: dict, k: int, index: int) -> list[dict]:
    """Every mask mode of scene `index` (the k-th of the set): one row each."""
    import peeropt as po
    from experiments.autofocus_eval.generator import make_scene

    seed = int(config["seed"])
    rec, truth = make_scene(seed, index)
    view = int(truth["view_index"])
    n = int(config["scenes"])
    frac = k / max(n - 1, 1)
    t_lo, t_hi = config["translation_noise_px"]
    r_lo, r_hi = config["rotation_noise_deg"]
    aperture = float(truth["aperture"])
    metres_per_px = float(truth["distance"]) / float(truth["focal_px"])
    t_sigma = metres_per_px * (t_lo + frac * (t_hi - t_lo))
    r_sigma = r_lo + frac * (r_hi - r_lo)
    noisy, _ = _perturb(rec, t_sigma, r_sigma, np.random.default_rng([seed, index, 7]), view)
    pw = truth["target_plane_world"]
    plane = po.Plane(np.asarray(pw["normal"], np.float32), np.float32(pw["offset"]), frame="world")
    true_img, weight = _integral(rec.with_masks(None), plane, view)
    region = weight >= len(rec) - 1e-3
    grey_true = _grey(true_img)
    span = float(np.ptp(grey_true[region])) if region.any() else 1.0
    before_img, _ = _integral(noisy.with_masks(None), plane, view)
    e0 = _errors(noisy, rec, view)
    a0 = alignment_px(noisy, rec, view, pw)
    row0 = {"seed": seed, "index": index, "band": truth["band"], "texture": truth["texture"],
            "width": int(rec.images.shape[2]), "height": int(rec.images.shape[1]), "views": len(rec),
            "aperture_m": aperture, "distance_m": float(truth["distance"]), "density": float(truth["density"]),
            "n_layers": len(truth["layers"]), "green": [bool(lay["green"]) for lay in truth["layers"]],
            "layer_kinds": [lay["kind"] for lay in truth["layers"]], "stamp": bool(truth["stamp"]),
            "translation_sigma_m": t_sigma, "rotation_sigma_deg": r_sigma, "covered_fraction": float(region.mean()),
            "rms_translation_before_m": e0[0], "rotation_before_deg": e0[1], "alignment_before_px": a0,
            "ssim_before": qm.ssim(_grey(before_img), grey_true, region, span)}
    opts = po.RefinePosesOptions(levels=tuple(int(f) for f in config["levels"]),
                                 max_translation=float(config["bound_ratio"]) * metres_per_px * t_hi,
                                 max_rotation=math.radians(float(config["max_rotation_deg"])),
                                 rounds=int(config["rounds"]))
    rows = []
    for mode in config["masks"]:
        start = _start(noisy, truth, mode)
        if start is None:
            continue
        t0 = time.perf_counter()
        try:
            out, rep = po.refine_poses(start, plane, options=opts)
        except po.PeeroptError as exc:  # reported per scene, the set goes on
            rows.append({**row0, "masks": mode, "error": str(exc)})
            continue
        seconds = time.perf_counter() - t0
        after_img, _ = _integral(out.with_masks(None), plane, view)
        e1 = _errors(out, rec, view)
        a1 = alignment_px(out, rec, view, pw)
        rows.append({**row0, "masks": mode, "error": None, "alignment_after_px": a1,
                     "alignment_reduction": 1.0 - a1 / max(a0, 1e-12), "rms_translation_after_m": e1[0],
                     "translation_reduction": 1.0 - e1[0] / max(e0[0], 1e-12), "rotation_after_deg": e1[1],
                     "ssim_after": qm.ssim(_grey(after_img), grey_true, region, span),
                     "at_bound": len(rep.at_bound), "not_converged": len(rep.not_converged), "seconds": seconds,
                     "depth": rep.depth})
        r = rows[-1]
        print(f"refine_poses_eval {seed}/{index} ({truth['band']}, D {truth['density']:.2f}): {mode}: "
              f"alignment {a0:.2f} -> {a1:.2f} px, {e0[0] * 100:.2f} -> {e1[0] * 100:.2f} cm, SSIM to true poses "
              f"{r['ssim_before']:.3f} -> "
              f"{r['ssim_after']:.3f} ({seconds:.1f} s)", flush=True)
    return rows


def summary(rows: list[dict]) -> dict:
    """Per mask mode: scenes, the median reduction of the alignment error (px) and of the translation error (m),
    how many improved and how many reached 70 %,
    the median SSIM to the true-pose integral after, the median rotation error before and after; and per band."""
    out = {}
    for mode in [m for m in MASK_MODES if any(r["masks"] == m for r in rows)]:
        rs = [r for r in rows if r["masks"] == mode and r.get("error") is None]
        red = np.array([r["translation_reduction"] for r in rs])
        al = np.array([r["alignment_reduction"] for r in rs])

        def median(key):
            return float(np.median([r[key] for r in rs])) if rs else float("nan")

        entry = {"scenes": len(rs), "errors": sum(1 for r in rows if r["masks"] == mode and r.get("error")),
                 "median_alignment_reduction": median("alignment_reduction"),
                 "alignment_improved": int(np.sum(al > 0)), "alignment_reduced_by_70pct": int(np.sum(al >= 0.7)),
                 "median_alignment_before_px": median("alignment_before_px"),
                 "median_alignment_after_px": median("alignment_after_px"),
                 "median_translation_reduction": median("translation_reduction"),
                 "improved": int(np.sum(red > 0)), "reduced_by_70pct": int(np.sum(red >= 0.7)),
                 "median_ssim_before": median("ssim_before"), "median_ssim_after": median("ssim_after"),
                 "median_rotation_before_deg": median("rotation_before_deg"),
                 "median_rotation_after_deg": median("rotation_after_deg"),
                 "median_seconds": median("seconds"),
                 "by_band": {}}
        for band in sorted({r["band"] for r in rs}):
            b = np.array([r["alignment_reduction"] for r in rs if r["band"] == band])
            entry["by_band"][band] = {"scenes": int(len(b)), "median_alignment_reduction": float(np.median(b))}
        out[mode] = entry
    return out


def _figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = [m for m in MASK_MODES if any(r["masks"] == m and r.get("error") is None for r in rows)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = {"truth": "tab:green", "vdvi": "tab:olive", "none": "tab:blue"}
    for m in modes:
        rs = [r for r in rows if r["masks"] == m and r.get("error") is None]
        d = np.array([r["density"] for r in rs])
        before = np.array([r["alignment_before_px"] for r in rs])
        after = np.array([r["alignment_after_px"] for r in rs])
        axes[0].scatter(before, after, s=18, color=colours[m], label=f"{MODE_LABELS[m]} ({len(rs)})")
        axes[1].scatter(d, 1.0 - after / np.maximum(before, 1e-9), s=18, color=colours[m], label=MODE_LABELS[m])
    ok = [r for r in rows if r.get("error") is None]
    lim = max(max(r["alignment_before_px"] for r in ok), float(np.percentile([r["alignment_after_px"] for r in ok],
                                                                              90))) * 1.05
    axes[0].plot([0, lim], [0, lim], "k:", lw=1, label="no change")
    axes[0].plot([0, lim], [0, 0.3 * lim], "k--", lw=0.8, label="70 % reduction")
    axes[0].set(xlabel="alignment error before (px, RMS on the target)", ylabel="after (px)", xlim=(0, lim),
                ylim=(0, lim),
                title="per scene")
    axes[0].legend(fontsize=8)
    axes[1].axhline(0.7, color="k", ls="--", lw=0.8)
    axes[1].axhline(0.0, color="k", ls=":", lw=1)
    axes[1].set(xlabel="occluder density of the reference view", ylabel="alignment error reduction",
                ylim=(-1.0, 1.05), title="reduction against density")
    fig.suptitle(f"Pose refinement on {len({(r['seed'], r['index']) for r in rows})} independent scenes "
                 f"(seed {rows[0]['seed']})")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    start = int(config.get("start", 0))
    rows = []
    for k in range(int(config["scenes"])):
        rows.extend(_scene_run(config, k, start + k))
    s = summary(rows)
    png = out_dir / config["output"]
    _figure(rows, png)
    save_json({"config": config, "rows": rows, "summary": s, "seconds": time.perf_counter() - t0},
              png.with_suffix(".json"))
    key = {}
    for mode, e in s.items():
        label = MODE_LABELS[mode]
        key[f"median alignment error reduction ({label})"] = round(e["median_alignment_reduction"], 3)
        key[f"scenes whose alignment error fell by >= 70 % ({label})"] = (
            f"{e['alignment_reduced_by_70pct']} / {e['scenes']}")
        key[f"median RMS translation error reduction ({label})"] = round(e["median_translation_reduction"], 3)
    return {"figure": png.name, "key_numbers": key, "summary": s}


if __name__ == "__main__":
    from experiments.common import load_config

    result = run(load_config(sys.argv[1] if len(sys.argv) > 1 else "refine_poses_eval"))
    print(result["key_numbers"])
