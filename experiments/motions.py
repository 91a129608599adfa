"""Figure 1: peering motions on the fence + foliage scene at equal samples.

Rotation, horizontal shift and diagonal shift (each at the largest aperture the reach allows) against the
optimised plan, all with the same number of views: the centre image, each motion's integral focused on the target,
and the clean reference, with SSIM/PSNR on covered pixels and each motion's seen fraction of the target.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.common import FIGURES, REPO, load_config, save_figure, save_json  # noqa: E402


def reach_for(config: dict):
    """The reach a config asks for: a robot config (IK with MJX), a `peeropt reach` JSON, or an ellipse."""
    import peeropt as po

    if config.get("reach_json"):
        return po.PlanarReach.from_description(REPO / config["reach_json"])
    if config.get("robot"):
        return str(REPO / config["robot"])
    rx, ry = config["polygon_radii_m"]
    a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    return po.PlanarReach(np.stack([rx * np.cos(a), ry * np.sin(a)], 1))


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import dataclasses

    import matplotlib.pyplot as plt

    from peeropt import compare_motions, load_scene

    scene = load_scene(REPO / config["scene"])
    if scene.fence is not None and config.get("fence_orientation"):
        fence = dataclasses.replace(scene.fence, orientation=config["fence_orientation"],
                                    bar_width_m=float(config.get("fence_bar_width_m", scene.fence.bar_width_m)))
        scene = scene.replace(fence=fence)
    n = int(config["samples"])
    p, results, timings = compare_motions(scene, reach_for(config), samples=n, objective=config["objective"],
                                          size=tuple(config["size"]),
                                          grid=tuple(config["grid"]), plan_width=int(config["plan_width"]),
                                          progress=True)
    rows = {k: {"ssim": r.ssim, "psnr_db": r.psnr_db, "seen_fraction": r.seen_fraction,
                "mean_visibility": r.mean_visibility, "aperture_m": r.aperture_m} for k, r in results.items()}
    first = results["horizontal"]
    centre = first.recording.images[len(first.recording) // 2].astype(np.float32).mean(-1) / first.recording.value_max
    ref = np.asarray(first.truth.reference, np.float32).mean(-1) / first.recording.value_max
    panels = [(k, r.integral) for k, r in results.items()]
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.6))
    tiles = [("centre image", centre)] + panels + [("clean reference", ref)]
    for ax, (title, img) in zip(axes.ravel(), tiles, strict=True):
        ax.imshow(img, cmap="gray", vmin=0, vmax=1)
        r = rows.get(title)
        if r:
            ap = f", A = {100 * r['aperture_m']:.0f} cm" if r["aperture_m"] else ""
            title = (f"{title}{ap}\nSSIM {r['ssim']:.3f}, PSNR {r['psnr_db']:.1f} dB, "
                     f"seen {100 * r['seen_fraction']:.1f} %")
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    how = "without masks" if config["objective"] == "contrast" else "with the true occlusion masks"
    fig.suptitle(f"{scene.name}: {n} views per motion, integrals {how} focused on the target at "
                 f"{scene.target_distance_m:g} m; plan objective: {config['objective']}", fontsize=10)
    out_dir = Path(out_dir)
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)
    data = {"scene": scene.name, "samples": n, "motions": rows, "seconds": timings}
    save_json(data, out_dir / (Path(config["output"]).stem + ".json"))
    key = {f"SSIM {k}": v["ssim"] for k, v in rows.items()}
    key.update({f"seen fraction {k}": v["seen_fraction"] for k, v in rows.items()})
    return {"figure": config["output"], "key_numbers": key, **data}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "motions")))
