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


@dataclasses.dataclass(frozen=True)
class _Focus:
    """The two autofocus runs of the horizontal recording and the focused, masked integral."""

    plain: object  # AutofocusResult without masks
    masked: object  # AutofocusResult with VDVI masks
    integral: object  # Integral on the masked result's surface


def _demo_scene(cfg: dict):
    """The default scene with the fence turned into a grid (a horizontal motion leaves the horizontal bars)."""
    from ._scenes.model import load_scene

    scene = load_scene(config_path("scenes", cfg["scene"]))
    if scene.fence is not None:
        scene = scene.replace(fence=dataclasses.replace(scene.fence, orientation=cfg["fence_orientation"],
                                                        bar_width_m=0.012))
    return scene


def _autofocus_stage(recording) -> _Focus:
    """Autofocus without masks and with VDVI vegetation masks (RGB: the leaf layers stop making the strongest
    peaks), and the integral on the masked result's surface."""
    from ._autofocus.search import autofocus
    from ._integrate.api import integrate
    from ._io.masks import vdvi_alpha

    plain = autofocus(recording, surface="plane")
    masked_rec = recording.with_masks(np.asarray(vdvi_alpha(recording.images, *VDVI_RAMP), np.float32))
    masked = autofocus(masked_rec, surface="plane")
    return _Focus(plain, masked, integrate(masked_rec, masked.surface))


def _depth_error_px(distance: float, truth: float, dof: float):
    """|1/d - 1/truth| in units of the one-pixel depth of field (inverse metres), or None without one."""
    return abs(1 / float(distance) - 1 / truth) / dof if dof == dof else None


def _summary(scene, cfg, n, size, p, results, horiz, focus: _Focus, timings) -> dict:
    from ._geometry.surfaces import surface_to_dict
    from ._planning.compare import REFERENCE_MOTIONS

    truth_d = float(horiz.truth.target_distance)
    af, af_plain = focus.masked, focus.plain
    f = float(horiz.recording.fx[0])
    dof = 1.0 / (f * float(af.aperture)) if getattr(af, "aperture", None) else float("nan")
    rows = {k: {"aperture_m": r.aperture_m, "seen_fraction": r.seen_fraction,
                "mean_visibility": r.mean_visibility, "ssim": r.ssim, "psnr_db": r.psnr_db}
            for k, r in results.items()}
    return {
        "scene": scene.name, "robot": cfg["robot"], "samples": n, "size": list(size),
        "target_distance_m": truth_d,
        "density_centre_view": float(horiz.truth.calibration.density),
        "motions": rows,
        "best_reference": max(REFERENCE_MOTIONS, key=lambda k: rows[k]["seen_fraction"]),
        "plan": {"duration_s": float(p.duration), "predicted": {k: float(v) for k, v in p.predicted.items()},
                 "all_poses_reachable": bool(np.all(p.feasible))},
        "autofocus_plain": {"distance_m": float(af_plain.distance), "reason": af_plain.reason,
                            "inverse_depth_error_px": _depth_error_px(af_plain.distance, truth_d, dof)},
        "autofocus": {"masks": f"VDVI ramp T, LB, UB = {VDVI_RAMP}",
                      "distance_m": float(af.distance), "true_distance_m": truth_d,
                      "inverse_depth_error_px": _depth_error_px(af.distance, truth_d, dof),
                      "evaluations": int(af.evaluations), "surface": surface_to_dict(af.surface),
                      "reason": af.reason},
        "seconds": {k: round(v, 2) for k, v in timings.items()},
    }


def _write_images(tmp: Path, p, results, horiz, focus: _Focus) -> dict:
    """The recording, the centre view, the reference, each motion's integral, the plan figure and the
    autofocused integral; returns motion name -> integral file name."""
    from ._io.recordings import save_recording
    from ._plots import plan_figure

    rec = horiz.recording
    save_recording(rec, tmp / "recording_horizontal")
    write_image(tmp / "centre.png", _png(rec.images[len(rec) // 2].astype(np.float32).mean(-1) / rec.value_max))
    write_image(tmp / "reference.png", _png(np.asarray(horiz.truth.reference, np.float32).mean(-1) / rec.value_max))
    files = {}
    for name, r in results.items():
        files[name] = "integral_" + name.replace(" ", "_") + ".png"
        write_image(tmp / files[name], _png(np.where(r.weight > 0, r.integral, 0)))
    plan_figure(p, tmp / "plan.png")
    fw = np.asarray(focus.integral.weight)
    write_image(tmp / "autofocus_vdvi.png",
                _png(np.where(fw > 0, np.asarray(focus.integral.image).mean(-1) / rec.value_max, 0)))
    return files


def _report(summary: dict, files: dict) -> str:
    """report.md: the pictures and numbers of `summary`."""
    rows, a, plain = summary["motions"], summary["autofocus"], summary["autofocus_plain"]
    truth_d, n = summary["target_distance_m"], summary["samples"]

    def ap(v):
        return "" if v["aperture_m"] is None else f"{100 * v['aperture_m']:.1f}"

    table = "\n".join(
        f"| {k} | {ap(v)} | {100 * v['seen_fraction']:.1f} | {v['mean_visibility']:.3f} | {v['ssim']:.3f} | "
        f"{v['psnr_db']:.1f} |" for k, v in rows.items())
    pics = " | ".join(f"![{k}]({files[k]})" for k in rows)
    timing = "\n".join(f"| {k} | {v:.1f} |" for k, v in summary["seconds"].items())
    err = "" if a["inverse_depth_error_px"] is None else f" ({a['inverse_depth_error_px']:.2f} px of disparity)"
    return f"""# peeropt demo

Scene `{summary['scene']}`: a target at {truth_d:g} m behind a fence and plants \
({100 * summary['density_centre_view']:.0f}% of the target hidden in the centre view). Robot `{summary['robot']}`
standing still; every motion uses {n} views inside its reach. The horizontal recording is in
`recording_horizontal/` (peeropt's manifest format).

| centre view | clean reference |
|---|---|
| ![centre](centre.png) | ![reference](reference.png) |

Integrals focused on the target:

| {" | ".join(rows)} |
|{'---|' * len(rows)}
| {pics} |

| motion | aperture (cm) | target seen by >= 1 view (%) | mean visibility | SSIM | PSNR (dB) |
|---|---|---|---|---|---|
{table}

The optimised plan (left: its path in the camera's motion plane over the reference motions):

![plan](plan.png)

Autofocus of the horizontal recording with VDVI vegetation masks (ramp T, LB, UB = {VDVI_RAMP}):
{a['distance_m']:.3f} m (truth {truth_d:g} m){err}, {a['evaluations']} integrator evaluations; {a['reason']}.
Without masks it finds {plain['distance_m']:.3f} m: {plain['reason']}
(the plants and the fence make the strongest peaks when nothing removes them).

![autofocused, VDVI-masked integral](autofocus_vdvi.png)

| step | seconds |
|---|---|
{timing}
"""


def _print_summary(out: Path, summary: dict) -> None:
    print(f"demo written to {out}/report.md")
    for k, v in summary["motions"].items():
        print(f"  {k:15s} seen {100 * v['seen_fraction']:5.1f}%  SSIM {v['ssim']:.3f}  PSNR {v['psnr_db']:.1f} dB")
    a, plain = summary["autofocus"], summary["autofocus_plain"]
    print(f"  autofocus with VDVI masks {a['distance_m']:.3f} m, without {plain['distance_m']:.3f} m (truth "
          f"{summary['target_distance_m']:g} m); total {summary['seconds']['total']:.0f} s")


def run_demo(out: Path, *, force: bool = False, samples: int | None = None, size=None) -> int:
    """Run the demo into the new directory `out` (refused if it exists, unless `force`): scene, reach, plan and
    the reference motions (`compare_motions`), autofocus, then the images, summary.json and report.md."""
    from tqdm import tqdm

    from ._planning.compare import compare_motions

    out = Path(out)
    if out.exists() and not force:  # refuse before the work, not after it
        raise OutputExistsError(out)
    cfg = dict(DEMO_DEFAULTS)
    n, size = int(samples or cfg["samples"]), tuple(size or cfg["size"])
    t_start = time.perf_counter()
    steps = tqdm(total=4, desc="demo", unit="step")
    steps.set_postfix_str("reach + plan + render")
    scene = _demo_scene(cfg)
    p, results, timings = compare_motions(scene, str(config_path("robots", cfg["robot"])), samples=n, size=size)
    steps.update()
    steps.set_postfix_str("autofocus")
    horiz = results["horizontal"]
    t0 = time.perf_counter()
    focus = _autofocus_stage(horiz.recording)
    timings["autofocus (plain + VDVI-masked)"] = time.perf_counter() - t0
    steps.update()
    steps.set_postfix_str("report")
    with atomic_dir(out, force=force) as tmp:
        files = _write_images(tmp, p, results, horiz, focus)
        summary = _summary(scene, cfg, n, size, p, results, horiz, focus, timings)
        summary["seconds"]["total"] = round(time.perf_counter() - t_start, 2)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        (tmp / "report.md").write_text(_report(summary, files))
    steps.update(2)
    steps.close()
    _print_summary(out, summary)
    return 0
