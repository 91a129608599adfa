"""Figure 9: the F0 recording: one input image next to integrals on world planes (canopy and ground)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.common import FIGURES, load_config, save_figure, save_json, shared_data  # noqa: E402


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po

    root = shared_data(config["recording"])
    if root is None:
        raise FileNotFoundError(f"the {config['recording']} recording is not in ../shared/data")
    rec = po.load_recording(root, fov_deg=config["fov_deg"], progress=True)
    view = int(config["view"])
    panels = [(f"input image {view}", rec.images[view, ..., 0].astype(np.float32), None)]
    numbers = {"images": len(rec), "view": view, "planes": []}
    for z in config["world_z"]:
        out = po.integrate(rec, po.Plane.world_z(float(z)), view)
        img, w = np.asarray(out.image[..., 0]), np.asarray(out.weight)
        panels.append((f"integral of {len(rec)} images, world plane z = {z:g} m", img, w))
        numbers["planes"].append({"world_z": z, "max_views": float(w.max()), "covered": float((w > 0).mean())})
    stack_z = [float(z) for z in config["stack_world_z"]]
    stack = po.focal_stack(rec, [po.Plane.world_z(z) for z in stack_z], view)
    stack_img, stack_w = np.asarray(stack.image[..., 0]), np.asarray(stack.weight)
    cols = max(len(panels), len(stack_z))
    fig, axes = plt.subplots(2, cols, figsize=(3.6 * cols, 7.6))
    for ax in axes.ravel():
        ax.axis("off")

    def show(ax, title, img, w):
        m = np.ones(img.shape, bool) if w is None else w >= 0.5 * w.max()
        lo, hi = np.percentile(img[m], [1, 99])
        ax.imshow(np.where(m, img, lo), cmap="gray", vmin=lo, vmax=hi)
        ax.set_title(title, fontsize=9)

    for ax, (title, img, w) in zip(axes[0], panels, strict=False):
        show(ax, title, img, w)
    for k, (ax, z) in enumerate(zip(axes[1], stack_z, strict=False)):
        show(ax, f"focal stack: z = {z:g} m", stack_img[k], stack_w[k])
    numbers["stack_world_z"] = stack_z
    fig.suptitle("F0 (thermal, airborne): an input image, integrals on world planes, and a focal stack of world "
                 "planes (z down; the autofocused integral is in autofocus_f0.png)", fontsize=10)
    out_dir = Path(out_dir)
    save_figure(fig, out_dir / config["output"])
    save_json(numbers, out_dir / (Path(config["output"]).stem + ".json"))
    plt.close(fig)
    key = {f"max views on z = {p['world_z']:g} m": p["max_views"] for p in numbers["planes"]}
    return {"figure": config["output"], "key_numbers": {"images": len(rec), **key}, **numbers}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "real_data")))
