"""`peeropt demo`: an end-to-end run on an embedded default scene, written to a new directory with a report."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ._io import atomic_dir, write_image

__all__ = ["run_demo"]


def _png(image, weight=None, lo=0.0, hi=1.0):
    img = np.clip((np.asarray(image, np.float32) - lo) / (hi - lo), 0, 1)
    if weight is not None:
        img = np.where((np.asarray(weight) > 0)[..., None] if img.ndim == 3 else np.asarray(weight) > 0, img, 0)
    return np.round(img * 255).astype(np.uint8)


def run_demo(out: Path, *, force: bool = False) -> int:
    """Build a textured plane behind a bar occluder, record it from shifted cameras, integrate, report."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    from ._integrate import focal_stack, integrate
    from ._recordings import save_recording
    from ._surfaces import Plane
    from ._synthetic import bars_occluder, pattern_texture, plane_recording, render_plane

    out = Path(out)
    steps = []
    t_start = time.perf_counter()
    target, occluder_z = 6.0, 2.0
    texture = pattern_texture
    occ = (occluder_z, bars_occluder(width=0.05, spacing=0.12, angle_deg=70.0), 0.1)
    rec, occluded = plane_recording(width=320, height=240, samples=25, aperture=0.3, distance=target,
                                    texture=texture, occluder=occ, dtype=np.uint8)
    centre = len(rec) // 2
    clean, _ = render_plane(rec.rotation[centre], rec.translation[centre], float(rec.fx[0]), rec.width, rec.height,
                            target, texture)
    steps.append(("simulate", time.perf_counter() - t_start))
    with atomic_dir(out, force=force) as tmp:
        save_recording(rec, tmp / "recording")
        t0 = time.perf_counter()
        focused = integrate(rec, Plane.at_distance(target))
        img = np.asarray(focused.image[..., 0]) / 255.0
        steps.append(("integrate on the target", time.perf_counter() - t0))
        at_occ = integrate(rec, Plane.at_distance(occluder_z))
        t0 = time.perf_counter()
        dists = 1.0 / np.linspace(1.0 / 1.5, 1.0 / 12.0, 8)
        stack = focal_stack(rec, dists.tolist())
        np.asarray(stack.image)
        steps.append(("focal stack of 8 layers", time.perf_counter() - t0))
        covered = np.asarray(focused.weight) == len(rec)
        single = rec.images[centre, ..., 0] / 255.0
        metrics = {}
        for name, im in (("centre image", single), ("integral on the target", img),
                         ("integral on the occluder", np.asarray(at_occ.image[..., 0]) / 255.0)):
            metrics[name] = {
                "ssim": float(structural_similarity(clean * covered, im * covered, data_range=1.0)),
                "psnr_db": float(peak_signal_noise_ratio(clean[covered], im[covered], data_range=1.0)),
            }
        write_image(tmp / "centre.png", _png(single))
        write_image(tmp / "integral_target.png", _png(img, focused.weight))
        write_image(tmp / "integral_occluder.png", _png(np.asarray(at_occ.image[..., 0]) / 255.0, at_occ.weight))
        write_image(tmp / "clean_reference.png", _png(clean))
        strip = np.concatenate([_png(np.asarray(stack.image[k, ..., 0]) / 255.0, stack.weight[k])
                                for k in range(0, 8, 2)], axis=1)
        write_image(tmp / "focal_stack.png", strip)
        summary = {
            "scene": {"target_distance_m": target, "occluder_distance_m": occluder_z, "images": len(rec),
                      "aperture_m": 0.3, "size": [rec.width, rec.height],
                      "occluded_fraction_centre": float(occluded[centre].mean())},
            "metrics_vs_clean_reference": metrics,
            "seconds": {k: round(v, 3) for k, v in steps},
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        rows = "\n".join(f"| {k} | {v['ssim']:.3f} | {v['psnr_db']:.1f} |" for k, v in metrics.items())
        timing = "\n".join(f"| {k} | {v:.2f} |" for k, v in steps)
        (tmp / "report.md").write_text(f"""# peeropt demo

A textured plane at {target} m behind bars at {occluder_z} m ({occluded[centre].mean() * 100:.0f}% of the centre
view hidden), seen by {len(rec)} cameras on a 0.3 m horizontal line. The recording is in `recording/`
(peeropt's manifest format; `peeropt integrate recording --distance {target} --out x.png` reproduces the
integral).

| centre image | integral on the target | integral on the occluder | clean reference |
|---|---|---|---|
| ![](centre.png) | ![](integral_target.png) | ![](integral_occluder.png) | ![](clean_reference.png) |

Against the clean reference (pixels all views cover):

| image | SSIM | PSNR (dB) |
|---|---|---|
{rows}

Focal stack, near to far (every second of 8 layers): ![](focal_stack.png)

| step | seconds (including compilation) |
|---|---|
{timing}
""")
    print(f"demo written to {out}/report.md")
    for k, v in metrics.items():
        print(f"  {k:26s} SSIM {v['ssim']:.3f}  PSNR {v['psnr_db']:.1f} dB")
    return 0
