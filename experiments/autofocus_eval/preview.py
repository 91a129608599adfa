"""A contact sheet of evaluation scenes: the reference (centre) view of each, with its knobs in the title.

    python -m experiments.autofocus_eval.preview [--seed 1] [--count 24] [--start 0] [--out figures/...png]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from experiments.autofocus_eval.generator import make_scene  # noqa: E402
from experiments.common import FIGURES, save_figure  # noqa: E402

__all__ = ["contact_sheet", "display_image"]


def display_image(images: np.ndarray, index: int) -> np.ndarray:
    """Image `index` of a (N, H, W, C) stack scaled to [0, 1] for display (thermal: its 1-99 % range)."""
    x = images[index].astype(np.float32)
    if images.dtype == np.uint8:
        x = x / 255.0
    else:
        lo, hi = np.percentile(x, [1, 99])
        x = (x - lo) / max(hi - lo, 1e-6)
    x = np.clip(x, 0.0, 1.0)
    return x[..., 0] if x.shape[-1] == 1 else x


def _title(truth: dict) -> str:
    layers = ", ".join(f"{lay['kind'][:4]}@{lay['ratio']:.2f}" for lay in truth["layers"]) or "none"
    fixed = f" +{'+'.join(truth['image_fixed'])}" if truth["image_fixed"] else ""
    return (f"#{truth['index']} {truth['band']} {truth['texture']} z={truth['distance']:.1f} m\n"
            f"D={truth['density']:.2f} [{layers}]{fixed}")


def contact_sheet(seed: int, indices, out: Path) -> Path:
    """Draw the reference views of scenes (seed, i) for i in `indices` into one PNG at `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    indices = list(indices)
    cols = min(6, len(indices))
    rows = math.ceil(len(indices) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.8 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, i in zip(axes.ravel(), indices):
        rec, truth = make_scene(seed, i)
        ax.imshow(display_image(rec.images, truth["view_index"]), cmap="gray", vmin=0, vmax=1,
                  interpolation="nearest")
        ax.set_title(_title(truth), fontsize=6.5)
    fig.suptitle(f"autofocus evaluation scenes, seed {seed}: reference views", fontsize=10)
    save_figure(fig, out)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--count", type=int, default=24)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--out", type=Path, default=FIGURES / "autofocus_eval_preview.png")
    args = ap.parse_args(argv)
    print(contact_sheet(args.seed, range(args.start, args.start + args.count), args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
