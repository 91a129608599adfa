"""Figure 6: a focal stack of 10 fronto-parallel layers from near to far, uniform in inverse depth, through a
fence and leaves onto a car, with the time the stack takes.

The stack is one `peeropt.focal_stack` call (one pass over the images for all layers). It is timed after a
first call that compiles it: the median of `timing_repeats` calls, each waited for with `block_until_ready`.
For comparison the same layers are integrated one `peeropt.integrate` call at a time. The sharpness of each
layer (Tenengrad with noise correction, over pixels seen by at least `min_coverage` of the views) shows
where the scene's surfaces lie.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def _median_seconds(fn, repeats: int) -> float:
    import jax

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt import focus_measure

    out_dir = Path(out_dir)
    n, aperture, size = qm.capture(config)
    scene, rec, gt, render_s = qm.render_config_scene(config)

    k = int(config["layers"])
    inv = np.linspace(1.0 / float(config["near_m"]), 1.0 / float(config["far_m"]), k)
    depths = (1.0 / inv).astype(np.float32)
    view = gt.reference_camera
    stack_fn = lambda: po.focal_stack(rec, depths, view)
    t0 = time.perf_counter()
    stack = jax.block_until_ready(stack_fn())
    first_s = time.perf_counter() - t0
    repeats = int(config["timing_repeats"])
    stack_s = _median_seconds(stack_fn, repeats)
    planes = [po.Plane.at_distance(float(d)) for d in depths]
    jax.block_until_ready(po.integrate(rec, planes[0], view))  # compile the single-layer call
    loop_s = _median_seconds(lambda: [po.integrate(rec, p, view) for p in planes], repeats)

    images, weights = np.asarray(stack.image), np.asarray(stack.weight)
    min_cov = float(config["min_coverage"])
    scores = np.array([float(focus_measure(images[i], weights[i], min_coverage=min_cov, num_views=n))
                       for i in range(k)])
    full = scene.sensor.full_scale

    fig = plt.figure(figsize=(16, 8.3))
    grid = fig.add_gridspec(3, 5, height_ratios=[1, 1, 0.9], hspace=0.22, wspace=0.04)
    for i in range(k):
        ax = fig.add_subplot(grid[i // 5, i % 5])
        qm.show(ax, images[i], f"layer {i + 1}: {depths[i]:.2f} m  (1/z = {inv[i]:.3f} /m)", full,
                weights[i] >= min_cov * n)
    ax = fig.add_subplot(grid[2, :3])
    ax.plot(inv, scores / scores.max(), "o-", color="tab:blue", label="Tenengrad of each layer (max = 1)")
    marks = [(1.0 / gt.target_distance, "target", "tab:red")]
    if scene.fence is not None:
        marks.append((1.0 / scene.fence.distance_m, "fence", "tab:gray"))
    for x, name, colour in marks:
        ax.axvline(x, color=colour, ls="--", lw=1)
        ax.text(x, 1.02, f" {name} {1 / x:g} m", color=colour, fontsize=8, transform=ax.get_xaxis_transform())
    if scene.foliage is not None:
        ax.axvspan(1.0 / scene.foliage.far_m, 1.0 / scene.foliage.near_m, color="tab:green", alpha=0.15,
                   label=f"leaves {scene.foliage.near_m:g}-{scene.foliage.far_m:g} m")
    ax.set(xlabel="inverse depth 1/z of the layer (1/m)", ylabel="relative sharpness")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[2, 3:])
    ax.axis("off")
    lines = [f"{k} layers, {n} views of {size[0]} x {size[1]} px, CPU ({jax.devices()[0].platform}, "
             f"{len(jax.devices())} device)",
             f"focal stack (one pass):  {stack_s * 1e3:.0f} ms  ({stack_s / k * 1e3:.1f} ms per layer)",
             f"{k} single integrals:      {loop_s * 1e3:.0f} ms",
             f"first call (compiles):   {first_s:.1f} s",
             f"median of {repeats} calls after compilation",
             f"sharpest layer: {depths[int(np.argmax(scores))]:.2f} m (target at {gt.target_distance:g} m)"]
    ax.text(0.02, 0.9, "\n".join(lines), va="top", family="monospace", fontsize=9, transform=ax.transAxes)
    fig.suptitle(f"Focal stack on '{scene.name}': {k} layers uniform in inverse depth from {config['near_m']:g} m "
                 f"to {config['far_m']:g} m ({n} views over a {aperture:g} m horizontal aperture)", fontsize=11)
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)

    numbers = {"config": config, "depths_m": depths.tolist(), "tenengrad": scores.tolist(),
               "stack_seconds": stack_s, "single_integrals_seconds": loop_s, "first_call_seconds": first_s,
               "render_seconds": render_s, "image_size_px": list(size), "views": n,
               "sharpest_depth_m": float(depths[int(np.argmax(scores))]), "target_m": float(gt.target_distance),
               "device": str(jax.devices()[0])}
    save_json(numbers, out_dir / (Path(config["output"]).stem + ".json"))
    key = {
        f"stack time, {k} layers x {n} views of {size[0]}x{size[1]} (ms)": round(stack_s * 1e3, 1),
        "per layer (ms)": round(stack_s / k * 1e3, 2),
        f"{k} single integrals (ms)": round(loop_s * 1e3, 1),
        "first call incl. compilation (s)": round(first_s, 2),
        "sharpest layer (m)": numbers["sharpest_depth_m"],
        "target (m)": numbers["target_m"],
    }
    return {"figure": config["output"], "key_numbers": key, **numbers}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "focal_stack"))["key_numbers"])
