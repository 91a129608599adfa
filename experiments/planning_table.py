"""Planned peering against the best reference motion on procedural scenes, at equal samples inside one reach."""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def scenes(config: dict):
    """The scene set: foliage densities x leaf sizes, then horizontal and diagonal fences (with light leaves)."""
    import peeropt as po

    cam = po.CameraSpec(50.0, int(config["plan_width"]), int(round(config["plan_width"] * 0.75)))
    target = po.Target(distance_m=4.0, texture=po.Texture("checker", 0.25, ("concrete", "white")),
                       objects=(po.SceneObject("text", (0.3, -0.2), 1.2, "black"),))
    out, i = [], 0
    for d in config["densities"]:
        for leaf in config["leaf_lengths_m"]:
            fol = po.Foliage(density=d, near_m=1.2, far_m=2.2, layers=3, leaf_length_m=leaf)
            out.append(po.Scene(name=f"foliage_d{d:g}_l{leaf:g}", seed=100 + i, camera=cam, target=target,
                                foliage=fol))
            i += 1
    for orient in config["fences"]:
        fence = po.Fence(distance_m=1.5, orientation=orient, angle_deg=45.0, bar_width_m=0.03, spacing_m=0.1)
        fol = po.Foliage(density=0.45, near_m=1.8, far_m=2.4, layers=2, leaf_length_m=0.06)
        out.append(po.Scene(name=f"fence_{orient}", seed=100 + i, camera=cam, target=target, fence=fence, foliage=fol))
        i += 1
    return out[: int(config.get("max_scenes", len(out)))]


def _ssim(rec, truth, zf):
    from skimage.metrics import structural_similarity

    import peeropt as po

    out = po.integrate(rec, po.Plane.at_distance(zf), po.Camera(rec.intrinsics()[0], po.Pose.identity()))
    img = np.asarray(out.image, np.float64).mean(-1)
    ref = truth.reference.astype(np.float64).mean(-1)
    return float(structural_similarity(img, ref, data_range=255.0)), float((np.asarray(out.weight) > 0).mean())


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt import simulate

    if config.get("robot"):
        robot = str(Path(__file__).resolve().parents[1] / config["robot"])
    else:
        a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        rx, ry = config["polygon_radii_m"]
        robot = po.PlanarReach(np.stack([rx * np.cos(a), ry * np.sin(a)], 1), max_pan=np.radians(20))
    n = int(config["samples"])
    size = (int(config["render_width"]), int(round(config["render_width"] * 0.75)))
    rows = []
    for scene in scenes(config):
        p = po.plan(scene, robot, samples=n, grid=tuple(config["grid"]), width=int(config["plan_width"]))
        best = max(p.references, key=lambda k: (p.references[k]["seen_fraction"], p.references[k]["mean_visibility"]))
        ref = p.references[best]
        reach = po.reach_model(robot)
        qr = reach.reference_params(best, ref["aperture_m"], n)
        ref_motion = po.Motion(best, p.motion.times, po.poses_from_params(qr, reach.pivot), p.motion.offsets)
        row = {"scene": scene.name, "best_reference": best, "plan_seen": p.predicted["seen_fraction"],
               "ref_seen": ref["seen_fraction"], "plan_mean_vis": p.predicted["mean_visibility"],
               "ref_mean_vis": ref["mean_visibility"], "plan_std_vis": p.predicted["std_visibility"],
               "ref_std_vis": ref["std_visibility"], "kept": p.stages["kept"], "plan_time_s": sum(p.timings.values())}
        row["unseen_ratio"] = (1 - row["plan_seen"]) / max(1 - row["ref_seen"], 1e-9)
        for tag, motion in (("plan", p.motion), ("ref", ref_motion)):
            rec, truth = simulate(scene, motion, size=size, with_masks=True)
            row[f"{tag}_ssim"], row[f"{tag}_covered"] = _ssim(rec, truth, scene.target.distance_m)
        rows.append(row)
    hard = [r for r in rows if 1 - r["ref_seen"] >= 0.05]
    key = {
        "scenes": len(rows),
        "scenes where the best reference leaves >= 5 % unseen": len(hard),
        "of those, unseen ratio <= 0.5": sum(r["unseen_ratio"] <= 0.5 for r in hard),
        "median unseen ratio (those)": float(np.median([r["unseen_ratio"] for r in hard])) if hard else None,
        "plan mean visibility higher": sum(r["plan_mean_vis"] > r["ref_mean_vis"] for r in rows),
        "plan visibility spread lower": sum(r["plan_std_vis"] < r["ref_std_vis"] for r in rows),
        "plan SSIM higher (fraction of scenes)": float(np.mean([r["plan_ssim"] > r["ref_ssim"] for r in rows])),
        "plan better in all three (SSIM, mean visibility, unseen halved where >= 5 %)": sum(
            r["plan_ssim"] > r["ref_ssim"] and r["plan_mean_vis"] > r["ref_mean_vis"]
            and (1 - r["ref_seen"] < 0.05 or r["unseen_ratio"] <= 0.5) for r in rows),
    }
    out_dir = Path(out_dir)
    stem = Path(config["output"]).stem
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    from peeropt import atomic_path

    with atomic_path(out_dir / f"{stem}.csv", force=True) as tmp:
        tmp.write_text(buf.getvalue())
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [1 - r["ref_seen"] for r in rows], 0.4, label="best reference")
    ax.bar(x + 0.2, [1 - r["plan_seen"] for r in rows], 0.4, label="plan")
    ax.set_ylabel("unseen fraction of the target")
    bx.bar(x - 0.2, [r["ref_ssim"] for r in rows], 0.4, label="best reference")
    bx.bar(x + 0.2, [r["plan_ssim"] for r in rows], 0.4, label="plan")
    bx.set_ylabel("SSIM of the masked integral vs clean")
    for a in (ax, bx):
        a.set_xticks(x, [r["scene"] for r in rows], rotation=80, fontsize=6)
        a.legend(fontsize=7)
    fig.suptitle(f"{n} samples, same reach: plan vs best of rotation / horizontal / diagonal")
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)
    data = {"rows": rows, "key_numbers": key}
    save_json(data, out_dir / f"{stem}.json")
    return {"figure": config["output"], "key_numbers": key, **data}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "planning_table"))["key_numbers"])
