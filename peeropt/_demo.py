"""`peeropt demo`: the main job end to end on an embedded default, written to a new directory with a report.

Steps: build the default scene (a car behind a fence and plants), work out the robot's reach, plan an optimised
peering motion and compare it with the reference motions (rotation, horizontal and diagonal shifts, each at the
largest aperture the reach allows) at equal samples, simulate each motion's recording, integrate it focused on
the target, autofocus the horizontal recording, and write report.md with the images and numbers.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ._errors import OutputExistsError
from ._io.files import atomic_dir, write_image
from ._io.resources import config_path

__all__ = ["run_demo", "DEMO_DEFAULTS"]

DEMO_DEFAULTS = {
    "scene": "fence_foliage",  # a configs/scenes name (a wheel carries a copy: peeropt/_resources.py)
    "fence_orientation": "grid",  # vertical + horizontal bars: a horizontal motion leaves the horizontal ones
    "robot": "anymal_like",
    "samples": 30,
    "size": (256, 192),
}
VDVI_RAMP = (0.1, 0.05, 0.15)  # T, LB, UB of the vegetation mask ramp


def _png(img):
    return np.round(np.clip(np.asarray(img, np.float32), 0, 1) * 255).astype(np.uint8)


def run_demo(out: Path, *, force: bool = False, samples: int | None = None, size=None) -> int:
    from tqdm import tqdm

    from ._autofocus.search import autofocus
    from ._geometry.surfaces import surface_to_dict
    from ._integrate.api import integrate
    from ._io.masks import vdvi_alpha
    from ._io.recordings import save_recording
    from ._planning.compare import REFERENCE_MOTIONS, compare_motions
    from ._plots import plan_figure
    from ._scenes.model import load_scene

    out = Path(out)
    if out.exists() and not force:  # refuse before the work, not after it
        raise OutputExistsError(out)
    cfg = dict(DEMO_DEFAULTS)
    n = int(samples or cfg["samples"])
    size = tuple(size or cfg["size"])
    t_start = time.perf_counter()
    steps = tqdm(total=4, desc="demo", unit="step")
    scene = load_scene(config_path("scenes", cfg["scene"]))
    if scene.fence is not None:
        scene = scene.replace(fence=dataclasses.replace(scene.fence, orientation=cfg["fence_orientation"],
                                                        bar_width_m=0.012))
    robot = str(config_path("robots", cfg["robot"]))
    steps.set_postfix_str("reach + plan + render")
    p, results, timings = compare_motions(scene, robot, samples=n, size=size)
    steps.update()
    steps.set_postfix_str("autofocus")
    horiz = results["horizontal"]
    t0 = time.perf_counter()
    af_plain = autofocus(horiz.recording, surface="plane")
    # RGB: drop vegetation with VDVI masks first, so leaf layers stop producing the strongest peaks.
    alpha = np.asarray(vdvi_alpha(horiz.recording.images, *VDVI_RAMP), np.float32)
    masked = horiz.recording.with_masks(alpha)
    af = autofocus(masked, surface="plane")
    focused = integrate(masked, af.surface)
    timings["autofocus (plain + VDVI-masked)"] = time.perf_counter() - t0
    steps.update()
    truth_d = float(horiz.truth.target_distance)
    f = float(horiz.recording.fx[0])
    dof = 1.0 / (f * float(af.aperture)) if getattr(af, "aperture", None) else float("nan")
    steps.set_postfix_str("report")
    with atomic_dir(out, force=force) as tmp:
        save_recording(horiz.recording, tmp / "recording_horizontal")
        rec = horiz.recording
        centre = rec.images[len(rec) // 2].astype(np.float32).mean(-1) / rec.value_max
        ref = np.asarray(horiz.truth.reference, np.float32).mean(-1) / rec.value_max
        write_image(tmp / "centre.png", _png(centre))
        write_image(tmp / "reference.png", _png(ref))
        files = {}
        for name, r in results.items():
            fname = "integral_" + name.replace(" ", "_") + ".png"
            write_image(tmp / fname, _png(np.where(r.weight > 0, r.integral, 0)))
            files[name] = fname
        plan_figure(p, tmp / "plan.png")
        fw = np.asarray(focused.weight)
        write_image(tmp / "autofocus_vdvi.png",
                    _png(np.where(fw > 0, np.asarray(focused.image).mean(-1) / rec.value_max, 0)))
        rows = {k: {"aperture_m": r.aperture_m, "seen_fraction": r.seen_fraction,
                    "mean_visibility": r.mean_visibility, "ssim": r.ssim, "psnr_db": r.psnr_db}
                for k, r in results.items()}
        best_ref = max(REFERENCE_MOTIONS, key=lambda k: rows[k]["seen_fraction"])
        summary = {
            "scene": scene.name, "robot": cfg["robot"], "samples": n, "size": list(size),
            "target_distance_m": truth_d,
            "density_centre_view": float(horiz.truth.calibration.density),
            "motions": rows,
            "best_reference": best_ref,
            "plan": {"duration_s": float(p.duration), "predicted": {k: float(v) for k, v in p.predicted.items()},
                     "all_poses_reachable": bool(np.all(p.feasible))},
            "autofocus_plain": {"distance_m": float(af_plain.distance), "reason": af_plain.reason,
                                "inverse_depth_error_px": abs(1 / float(af_plain.distance) - 1 / truth_d) / dof
                                if dof == dof else None},
            "autofocus": {"masks": f"VDVI ramp T, LB, UB = {VDVI_RAMP}",
                          "distance_m": float(af.distance), "true_distance_m": truth_d,
                          "inverse_depth_error_px": abs(1 / float(af.distance) - 1 / truth_d) / dof
                          if dof == dof else None,
                          "evaluations": int(af.evaluations), "surface": surface_to_dict(af.surface),
                          "reason": af.reason},
            "seconds": {k: round(v, 2) for k, v in timings.items()},
        }
        summary["seconds"]["total"] = round(time.perf_counter() - t_start, 2)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        def ap(v):
            return "" if v["aperture_m"] is None else f"{100 * v['aperture_m']:.1f}"

        table = "\n".join(
            f"| {k} | {ap(v)} | {100 * v['seen_fraction']:.1f} | {v['mean_visibility']:.3f} | {v['ssim']:.3f} | "
            f"{v['psnr_db']:.1f} |" for k, v in rows.items())
        pics = " | ".join(f"![{k}]({files[k]})" for k in rows)
        heads = " | ".join(rows)
        timing = "\n".join(f"| {k} | {v:.1f} |" for k, v in summary["seconds"].items())
        a = summary["autofocus"]
        err = "" if a["inverse_depth_error_px"] is None else f" ({a['inverse_depth_error_px']:.2f} px of disparity)"
        (tmp / "report.md").write_text(f"""# peeropt demo

Scene `{scene.name}`: a target at {truth_d:g} m behind a fence and plants ({100 * summary['density_centre_view']:.0f}%
of the target hidden in the centre view). Robot `{cfg['robot']}` standing still; every motion uses {n} views inside
its reach. The horizontal recording is in `recording_horizontal/` (peeropt's manifest format).

| centre view | clean reference |
|---|---|
| ![centre](centre.png) | ![reference](reference.png) |

Integrals focused on the target:

| {heads} |
|{'---|' * len(rows)}
| {pics} |

| motion | aperture (cm) | target seen by >= 1 view (%) | mean visibility | SSIM | PSNR (dB) |
|---|---|---|---|---|---|
{table}

The optimised plan (left: its path in the camera's motion plane over the reference motions):

![plan](plan.png)

Autofocus of the horizontal recording with VDVI vegetation masks (ramp T, LB, UB = {VDVI_RAMP}):
{a['distance_m']:.3f} m (truth {truth_d:g} m){err}, {a['evaluations']} integrator evaluations; {a['reason']}.
Without masks it finds {summary['autofocus_plain']['distance_m']:.3f} m: {summary['autofocus_plain']['reason']}
(the plants and the fence make the strongest peaks when nothing removes them).

![autofocused, VDVI-masked integral](autofocus_vdvi.png)

| step | seconds |
|---|---|
{timing}
""")
    steps.update(2)
    steps.close()
    print(f"demo written to {out}/report.md")
    for k, v in rows.items():
        print(f"  {k:15s} seen {100 * v['seen_fraction']:5.1f}%  SSIM {v['ssim']:.3f}  PSNR {v['psnr_db']:.1f} dB")
    plain_d = summary["autofocus_plain"]["distance_m"]
    print(f"  autofocus with VDVI masks {a['distance_m']:.3f} m, without {plain_d:.3f} m (truth {truth_d:g} m); "
          f"total {summary['seconds']['total']:.0f} s")
    return 0
