"""Pose refinement by focusing: known pose noise on simulated scenes and on F0, recovered by `refine_poses`.

Simulated scenes (`runs` seeds, foliage densities up to 0.6, horizontal motions of 20-30 cm): the poses of all
views but the middle one (the view, held fixed by the "view" gauge) are perturbed by Gaussian noise, translation
sigma from 1 to 5 cm and rotation sigma from 0.1 to 0.5 degrees spread over the runs, and refined on the target
plane (its true distance). Measured per run: the RMS translation error and the mean rotation error of the
perturbed views before and after, and the SSIM of the integral (no masks) against the clean reference on the
target pixels every view covers, before, after and with the true poses. Each run is refined once per entry of
`masks` (`MASK_MODES`): with the ground-truth occluder masks in the recording ("truth"), with VDVI masks from
the images ("vdvi"), without masks and the default options (each view pixel at its own depth, "none"), and
without masks with every pixel on the plane ("none-surface").

F0 (real): every `f0_every`-th image on the floor plane; known noise added to the recorded poses and refined
back (the residual against the recorded poses), and the recorded poses refined as they are (the change of the
floor integral's Tenengrad and the size of the corrections; the recorded poses are not ground truth).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, save_json, shared_data  # noqa: E402


def _perturb(rec, t_sigma: float, r_sigma_deg: float, rng, keep: int):
    """The recording with Gaussian pose noise on every image but `keep`: (recording, translation noise (N, 3))."""
    from peeropt._refine.corrections import rodrigues_np

    n = len(rec)
    dt = rng.normal(0.0, t_sigma, (n, 3))
    dr = rng.normal(0.0, math.radians(r_sigma_deg), (n, 3))
    dt[keep], dr[keep] = 0.0, 0.0
    return dataclasses.replace(rec, rotation=rec.rotation @ rodrigues_np(dr), translation=rec.translation + dt), dt


def _errors(rec, truth_rec, keep: int):
    """(RMS translation error (m), mean rotation error (degrees), per-image translation errors) over the images
    other than `keep`."""
    others = np.arange(len(rec)) != keep
    e = np.linalg.norm(rec.translation - truth_rec.translation, axis=1)
    cos = (np.trace(np.swapaxes(rec.rotation, 1, 2) @ truth_rec.rotation, axis1=1, axis2=2) - 1) / 2
    rot = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return float(np.sqrt(np.mean(e[others] ** 2))), float(rot[others].mean()), e


def _integral(rec, plane, view):
    import peeropt as po

    out = po.integrate(rec, plane, view)
    return np.asarray(out.image), np.asarray(out.weight)


def _sim_case(config: dict, k: int):
    """Scene, recording and truth of run k, with its noise levels."""
    import peeropt as po

    scenes, dens, aps = config["scenes"], config["densities"], config["apertures_m"]
    runs = int(config["runs"])
    frac = k / max(runs - 1, 1)
    t_lo, t_hi = config["translation_noise_m"]
    r_lo, r_hi = config["rotation_noise_deg"]
    density = float(dens[k % len(dens)])
    scene = qm.load_scene(scenes[k % len(scenes)])
    scene = qm.with_foliage(scene, density=max(density, 1e-3))
    rec, gt = po.simulate(scene, "horizontal", samples=int(config["samples"]), aperture=float(aps[k % len(aps)]),
                          size=(int(config["width_px"]), int(config["height_px"])), seed=k, with_masks=True)
    return rec, gt, {"run": k, "scene": scene.name, "density": density, "aperture_m": float(aps[k % len(aps)]),
                     "translation_sigma_m": t_lo + frac * (t_hi - t_lo),
                     "rotation_sigma_deg": r_lo + frac * (r_hi - r_lo)}


def _options(config: dict, prefix: str = ""):
    import peeropt as po

    return po.RefinePosesOptions(levels=tuple(int(f) for f in config[f"{prefix}levels"]),
                                 max_translation=float(config[f"{prefix}max_translation_m"]),
                                 max_rotation=math.radians(float(config[f"{prefix}max_rotation_deg"])),
                                 rounds=int(config["rounds"]))


MASK_MODES = ("truth", "vdvi", "none", "none-surface")
MODE_LABELS = {"truth": "true masks", "vdvi": "VDVI masks", "none": "no masks, depth sweep",
               "none-surface": "no masks, plane only"}


def _start(noisy, mode: str):
    """The perturbed recording as refined in mask mode `mode`: "truth" keeps the renderer's occluder masks,
    "vdvi" replaces them with masks computed from the images (the vegetation index and the demo's ramp, as
    `peeropt demo` and `--vdvi` use), "none" drops them (the default options then place each view pixel at
    its own depth, `depth="sweep"`), "none-surface" drops them and keeps every pixel on the surface
    (`depth="surface"`: the robust loss alone)."""
    import peeropt as po
    from peeropt._demo import VDVI_RAMP

    if mode == "truth":
        return noisy
    if mode == "vdvi":
        return noisy.with_masks(np.asarray(po.vdvi_alpha(noisy.images, *VDVI_RAMP), np.float32))
    if mode in ("none", "none-surface"):
        return noisy.with_masks(None)
    raise ValueError(f"masks: unknown mode {mode!r}; expected one of {', '.join(MASK_MODES)}")


def _sim_run(config: dict, k: int) -> tuple[list[dict], dict]:
    """Every mask mode of run k: (rows, images for the figure)."""
    import peeropt as po

    rec, gt, row0 = _sim_case(config, k)
    view = len(rec) // 2
    noisy, _ = _perturb(rec, row0["translation_sigma_m"], row0["rotation_sigma_deg"], np.random.default_rng(k),
                        view)
    plane = po.Plane.at_distance(float(gt.target_distance))
    full = gt.scene.sensor.full_scale
    # The integrals that are scored have no masks: the plain mean of the views, as a user without masks sees it.
    true_img, weight = _integral(rec.with_masks(None), plane, view)
    region = (gt.reference_labels == po.LABELS["target"]) & (weight >= len(rec) - 1e-3)
    before_img, _ = _integral(noisy.with_masks(None), plane, view)
    rows, shown = [], {"true poses": true_img, "before": before_img}
    e0 = _errors(noisy, rec, view)
    for mode in config["masks"]:
        start = _start(noisy, mode)
        t0 = time.perf_counter()
        opts = _options(config)
        if mode == "none-surface":
            opts = dataclasses.replace(opts, depth="surface")
        out, rep = po.refine_poses(start, plane, options=opts)
        seconds = time.perf_counter() - t0
        out = out.with_masks(None)
        after_img, _ = _integral(out, plane, view)
        e1 = _errors(out, rec, view)
        rows.append({**row0, "masks": mode, "rms_translation_before_m": e0[0], "rms_translation_after_m": e1[0],
                     "translation_reduction": 1.0 - e1[0] / max(e0[0], 1e-12),
                     "rotation_before_deg": e0[1], "rotation_after_deg": e1[1],
                     "ssim_true": qm.ssim(true_img, gt.reference, region, full),
                     "ssim_before": qm.ssim(before_img, gt.reference, region, full),
                     "ssim_after": qm.ssim(after_img, gt.reference, region, full),
                     "at_bound": len(rep.at_bound), "not_converged": len(rep.not_converged), "seconds": seconds,
                     "depth": rep.depth, "off_surface": list(rep.off_surface)})
        shown[f"after ({MODE_LABELS[mode]})"] = after_img
        shown[f"errors {MODE_LABELS[mode]}"] = e1[2]
    shown["errors before"] = e0[2]
    return rows, {**shown, "full": full}


def _summary(rows: list[dict]) -> dict:
    out = {}
    for mode in sorted({r["masks"] for r in rows}):
        rs = [r for r in rows if r["masks"] == mode]
        red = np.array([r["translation_reduction"] for r in rs])
        gap = np.array([r["ssim_true"] - r["ssim_after"] for r in rs])
        out[mode] = {"runs": len(rs), "median_translation_reduction": float(np.median(red)),
                     "median_ssim_gap_after": float(np.median(gap)),
                     "median_ssim_gap_before": float(np.median([r["ssim_true"] - r["ssim_before"] for r in rs])),
                     "runs_ssim_within_0.02": int(np.sum(gap <= 0.02)),
                     "median_rotation_before_deg": float(np.median([r["rotation_before_deg"] for r in rs])),
                     "median_rotation_after_deg": float(np.median([r["rotation_after_deg"] for r in rs])),
                     "median_seconds": float(np.median([r["seconds"] for r in rs]))}
    return out


def _floor_sharpness(rec, plane, view) -> float:
    """Tenengrad of the full-resolution floor integral over the pixels at least half the views cover."""
    import peeropt as po

    image, weight = _integral(rec, plane, view)
    return float(po.focus_measure(image, weight, measure="teng", min_weight=0.5 * len(rec)))


def _f0(config: dict) -> dict | None:
    """F0: known noise recovered, and the recorded poses refined (None when the data are absent)."""
    import peeropt as po

    root = shared_data(config["f0"])
    if root is None:
        return None
    rec = po.load_recording(root, fov_deg=float(config["f0_fov_deg"]))
    rec = rec.subset(slice(None, None, int(config["f0_every"])))
    view = len(rec) // 2
    plane = po.Plane.world_z(float(config["f0_world_z"]))
    opts = _options(config, "f0_")
    noisy, _ = _perturb(rec, float(config["f0_translation_noise_m"]), float(config["f0_rotation_noise_deg"]),
                        np.random.default_rng(0), view)
    t0 = time.perf_counter()
    back, rep_noisy = po.refine_poses(noisy, plane, options=opts)
    noisy_s = time.perf_counter() - t0
    e0, e1 = _errors(noisy, rec, view), _errors(back, rec, view)
    from experiments.refine_poses_eval import alignment_px

    floor = {"normal": np.asarray(plane.normal, np.float64).tolist(), "offset": float(plane.offset)}
    a0, a1 = alignment_px(noisy, rec, view, floor), alignment_px(back, rec, view, floor)
    t0 = time.perf_counter()
    refined, rep = po.refine_poses(rec, plane, options=opts)
    recorded_s = time.perf_counter() - t0
    moved = np.linalg.norm(rep.translation_m, axis=1)
    return {
        "images": len(rec), "view": view, "world_z": float(config["f0_world_z"]),
        "noise_rms_translation_m": e0[0], "residual_rms_translation_m": e1[0],
        "noise_rotation_deg": e0[1], "residual_rotation_deg": e1[1], "noisy_seconds": noisy_s,
        "noise_alignment_px": a0, "residual_alignment_px": a1,
        "noisy_objective_before": list(rep_noisy.objective_before),
        "noisy_objective_after": list(rep_noisy.objective_after),
        "recorded_objective_before": list(rep.objective_before), "recorded_objective_after": list(rep.objective_after),
        "recorded_median_move_m": float(np.median(moved)), "recorded_max_move_m": float(moved.max()),
        "recorded_median_rotation_deg": float(np.degrees(np.median(rep.rotation))),
        "recorded_max_rotation_deg": float(np.degrees(rep.rotation.max())), "recorded_seconds": recorded_s,
        "recorded_at_bound": len(rep.at_bound), "recorded_not_converged": len(rep.not_converged),
        "floor_teng_recorded": _floor_sharpness(rec, plane, view),
        "floor_teng_refined": _floor_sharpness(refined, plane, view),
        "floor_teng_noisy": _floor_sharpness(noisy, plane, view),
        "floor_teng_noisy_refined": _floor_sharpness(back, plane, view),
    }


def _figure(shown: dict, row: dict, path: Path) -> None:
    import peeropt as po

    integrals = {k: v for k, v in shown.items() if k in ("before", "true poses") or k.startswith("after")}
    order = ["before"] + [k for k in integrals if k.startswith("after")] + ["true poses"]
    errors = {k.removeprefix("errors "): v for k, v in shown.items() if k.startswith("errors ")}
    title = (f"run {row['run']}: {row['scene']}, D = {row['density']:.2f}, aperture {row['aperture_m'] * 100:.0f} cm, "
             f"noise {row['translation_sigma_m'] * 100:.1f} cm / {row['rotation_sigma_deg']:.2f} deg")
    po.refine_figure({k: integrals[k] for k in order}, errors, path, value_max=shown["full"], force=True,
                     title=title)


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    out_dir = Path(out_dir)
    rows, shown, shown_row = [], None, None
    t0 = time.perf_counter()
    for k in range(int(config["runs"])):
        got, images = _sim_run(config, k)
        rows.extend(got)
        print(f"refine_poses run {k}: " + "; ".join(
            f"{r['masks']} masks: {r['rms_translation_before_m'] * 100:.2f} -> {r['rms_translation_after_m'] * 100:.2f}"
            f" cm, SSIM {r['ssim_before']:.3f} -> {r['ssim_after']:.3f} (true poses {r['ssim_true']:.3f})"
            for r in got), flush=True)
        if shown is None or got[0]["density"] >= shown_row["density"]:
            shown, shown_row = images, got[0]
    sim_s = time.perf_counter() - t0
    summary = _summary(rows)
    f0 = _f0(config)
    png = out_dir / config["output"]
    _figure(shown, shown_row, png)
    save_json({"rows": rows, "summary": summary, "f0": f0, "simulated_seconds": sim_s}, png.with_suffix(".json"))
    key = {}
    for mode, s in summary.items():
        key[f"median RMS translation error reduction ({mode} masks)"] = round(s["median_translation_reduction"], 3)
        key[f"median SSIM gap to true poses, after ({mode} masks)"] = round(s["median_ssim_gap_after"], 4)
    if f0 is not None:
        key["F0 known noise: RMS translation before / after (m)"] = (
            f"{f0['noise_rms_translation_m']:.3f} / {f0['residual_rms_translation_m']:.3f}")
        key["F0 known noise: alignment on the floor before / after (px)"] = (
            f"{f0['noise_alignment_px']:.2f} / {f0['residual_alignment_px']:.2f}")
        key["F0 recorded: median / max move (m)"] = (
            f"{f0['recorded_median_move_m']:.3f} / {f0['recorded_max_move_m']:.3f}")
    return {"figure": png.name, "key_numbers": key, "summary": summary, "f0": f0}


if __name__ == "__main__":
    from experiments.common import load_config

    result = run(load_config(sys.argv[1] if len(sys.argv) > 1 else "refine_poses"))
    print(result["key_numbers"])
