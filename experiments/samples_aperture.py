"""Figure 3: quality of the focused integral against the number of views N (at a fixed aperture) and against
the aperture width A (at a fixed N), with the visibility model's effective number of views N_eff marked.

Every view of both sweeps is a horizontal offset of the centre camera, so all distinct offsets are rendered in
one recording (one scene bake, one renderer compilation) and each configuration picks its views from it. The
configurations are padded to the largest N with views of alpha 0 (they add nothing to the sums or the weight)
so that they share one shape, stacked, and integrated with `sharded_map` over every JAX device.

Quality is measured on one pixel set for all configurations: target pixels seen by every view of every
configuration (the widest aperture is the most restrictive).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import metrics as qm  # noqa: E402
from experiments.common import FIGURES, load_config, save_figure, save_json  # noqa: E402


def _offsets(n: int, aperture: float) -> np.ndarray:
    """x offsets (metres) of a horizontal shift of n views over `aperture` (as `horizontal_shift` places them)."""
    return np.zeros(1) if n == 1 else np.linspace(-0.5, 0.5, n) * aperture


def run(config: dict, out_dir: Path = FIGURES) -> dict:
    import jax
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import peeropt as po
    from peeropt import LABELS, ordered_points, sharded_map, simulate

    out_dir = Path(out_dir)
    size = (int(config["width_px"]), int(config["height_px"]))
    scene = qm.with_foliage(qm.load_scene(config["scene"]), density=float(config["density"]))
    fixed_a, fixed_n = float(config["fixed_aperture_m"]), int(config["fixed_samples"])
    configs = [("samples", int(n), fixed_a) for n in config["samples"]]
    configs += [("aperture", fixed_n, float(a)) for a in config["apertures_m"]]

    # All distinct offsets, rendered once; offsets are compared on a 0.1 mm grid.
    wanted = [_offsets(n, a) for _, n, a in configs]
    keys = np.unique(np.round(np.concatenate(wanted) * 1e4).astype(np.int64))
    xs = keys / 1e4
    t0 = time.perf_counter()
    rec, gt = simulate(scene, ordered_points(np.stack([xs, np.zeros_like(xs)], 1)), size=size,
                       seed=int(config["seed"]))
    render_s = time.perf_counter() - t0

    n_max = max(n for _, n, _ in configs)
    index = np.zeros((len(configs), n_max), np.int64)
    active = np.zeros((len(configs), n_max), bool)
    for c, off in enumerate(wanted):
        idx = np.searchsorted(keys, np.round(off * 1e4).astype(np.int64))
        index[c, : len(idx)] = idx
        index[c, len(idx):] = idx[0]  # padding: any view, with alpha 0
        active[c, : len(idx)] = True
    cams = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[index]), rec.cameras())
    batch = {"images": jnp.asarray(rec.images[index]), "cameras": cams, "active": jnp.asarray(active),
             "visible": jnp.asarray(~gt.masks[index])}
    view, focus = gt.reference_camera, float(gt.target_distance)
    plane = po.Plane.at_distance(jnp.float32(focus))

    def one(item):
        on = item["active"][:, None, None].astype(jnp.float32)
        shape = item["visible"].shape
        plain = po.integrate_arrays(item["images"], item["cameras"], view, plane, jnp.broadcast_to(on, shape))
        masked = po.integrate_arrays(item["images"], item["cameras"], view, plane, on * item["visible"])
        return plain.image, plain.weight, masked.weight

    t0 = time.perf_counter()
    images, weight, masked_weight = (np.asarray(a) for a in sharded_map(one, batch))
    integrate_s = time.perf_counter() - t0

    counts = active.sum(1)
    evaluate = gt.reference_labels == LABELS["target"]
    for c in range(len(configs)):
        evaluate &= weight[c] >= counts[c] - 1e-3
    density = float(gt.calibration.density)
    z_o, s = qm.foliage_model_geometry(scene)
    full, ref = scene.sensor.full_scale, gt.reference
    rows = []
    for c, (sweep, n, a) in enumerate(configs):
        v = (masked_weight[c] / np.maximum(weight[c], 1e-9))[evaluate]
        neff = float(qm.n_eff(n, a, z_o, focus, s))
        rows.append({
            "sweep": sweep, "samples": n, "aperture_m": a, "n_eff_model": neff,
            "ssim": qm.ssim(images[c], ref, evaluate, full), "psnr_db": qm.psnr(images[c], ref, evaluate, full),
            "seen_by_any": float(np.mean(v * n >= 0.5)), "visible_std": float(v.std()),
            "model_seen_by_any": float(qm.seen_by_any(density, neff)),
            "model_visible_std": float(qm.visible_std(density, neff)),
        })
    centre = int(np.searchsorted(keys, 0))
    centre_ssim = qm.ssim(rec.images[centre], ref, evaluate, full)
    centre_psnr = qm.psnr(rec.images[centre], ref, evaluate, full)
    centre_visible = float(1.0 - gt.masks[centre][evaluate].mean())

    fig, axes = plt.subplots(2, 4, figsize=(17, 7.8), gridspec_kw={"width_ratios": [1, 1, 1, 1.25]})
    for r, (sweep, key, xlabel) in enumerate((("samples", "samples", "number of views N"),
                                               ("aperture", "aperture_m", "aperture width A (m)"))):
        sel = [row for row in rows if row["sweep"] == sweep]
        x = np.array([row[key] for row in sel], float)
        get = lambda k, sel=sel: np.array([row[k] for row in sel])
        fixed = f"A = {fixed_a:g} m" if sweep == "samples" else f"N = {fixed_n}"
        panels = (("ssim", "SSIM", centre_ssim, None), ("psnr_db", "PSNR (dB)", centre_psnr, None),
                  ("seen_by_any", "target seen by >= 1 view", centre_visible, "model_seen_by_any"))
        for ax, (k, label, base, model) in zip(axes[r, :3], panels, strict=True):
            ax.plot(x, get(k), "o-", color="tab:blue", label=f"integral ({fixed})")
            if model:
                ax.plot(x, get(model), "--", color="tab:blue", lw=1, label="model: 1 - D^N_eff")
            ax.axhline(base, color="tab:gray", ls=":", label="centre image")
            ax.set(xlabel=xlabel, ylabel=label)
            ax.set_xscale("log")
            ax.set_xticks(x, [f"{v:g}" for v in x], fontsize=7)
            ax.minorticks_off()
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="lower right")
        ax = axes[r, 3]
        ax.plot(x, get("visible_std"), "o-", color="tab:blue", label="integral (measured)")
        ax.plot(x, get("model_visible_std"), "--", color="tab:blue", lw=1, label="model: sqrt(D(1-D)/N_eff)")
        ax.axhline(float(qm.visible_std(density, 1.0)), color="tab:gray", ls=":", label="centre image (N_eff = 1)")
        ax.set(xlabel=xlabel, ylabel="std of per-pixel visibility", xscale="log")
        ax.set_xticks(x, [f"{v:g}" for v in x], fontsize=7)
        ax.minorticks_off()
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
        if sweep == "samples":
            neff_fixed = float(qm.n_eff(10**9, fixed_a, z_o, focus, s))  # the aperture's cap on N_eff
            for ax in axes[r]:
                ax.axvline(neff_fixed, color="tab:red", lw=1.2, alpha=0.8)
                ax.text(neff_fixed, 0.5, f" N = N_eff = {neff_fixed:.1f}", color="tab:red", fontsize=7,
                        transform=ax.get_xaxis_transform())
        else:
            neffs = get("n_eff_model")
            for ax in axes[r]:
                top = ax.secondary_xaxis("top")
                top.set_xticks(x, [f"{v:.1f}" for v in neffs], fontsize=7, color="tab:red")
                top.set_xlabel("N_eff (model)", fontsize=7, color="tab:red")
                top.tick_params(axis="x", which="minor", top=False)
    axes[0, 0].set_title(f"quality against N at A = {fixed_a:g} m", fontsize=9, loc="left")
    axes[1, 0].set_title(f"quality against A at N = {fixed_n}", fontsize=9, loc="left", pad=22)
    fig.suptitle(f"Samples and aperture on '{scene.name}' (D = {density:.2f}, target at {focus:g} m, leaves "
                 f"{scene.foliage.near_m:g}-{scene.foliage.far_m:g} m; N_eff = min(N, 1 + A (1 - z_o/z_f) / s), "
                 f"z_o = {z_o:.2f} m, s = {s:g} m)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out_dir / config["output"])
    plt.close(fig)

    stem = Path(config["output"]).stem
    numbers = {"config": config, "devices": len(jax.devices()), "density_measured": density, "focus_m": focus,
               "model_occluder_depth_m": z_o, "model_occluder_size_m": s, "rendered_views": len(rec),
               "evaluated_pixels": int(evaluate.sum()), "centre": {"ssim": centre_ssim, "psnr_db": centre_psnr,
                                                                   "visible": centre_visible},
               "render_seconds": render_s, "integrate_seconds_incl_compile": integrate_s, "rows": rows}
    save_json(numbers, out_dir / f"{stem}.json")
    qm.save_csv(rows, out_dir / f"{stem}.csv")
    by_n = [r for r in rows if r["sweep"] == "samples"]
    by_a = [r for r in rows if r["sweep"] == "aperture"]
    key = {
        "SSIM centre image": centre_ssim,
        f"SSIM, N = {by_n[-1]['samples']}, A = {fixed_a:g} m": by_n[-1]["ssim"],
        f"N_eff at A = {fixed_a:g} m (model)": float(qm.n_eff(10**9, fixed_a, z_o, focus, s)),
        f"SSIM, N = {fixed_n}, A = {by_a[-1]['aperture_m']:g} m": by_a[-1]["ssim"],
        f"N_eff at A = {by_a[-1]['aperture_m']:g} m, N = {fixed_n} (model)": by_a[-1]["n_eff_model"],
        "rendered views": len(rec),
    }
    return {"figure": config["output"], "key_numbers": key, **numbers}


if __name__ == "__main__":
    print(run(load_config(sys.argv[1] if len(sys.argv) > 1 else "samples_aperture"))["key_numbers"])
