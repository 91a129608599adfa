"""Helpers of the simulated-scene experiments: scenes by name, quality on covered pixels, the visibility model.

Quality is always measured against `GroundTruth.reference` (the clean centre view) and only on the pixels an
experiment says are covered; SSIM is skimage's (7 x 7 uniform window), so the mask is eroded by the window's
radius first: an uncovered pixel (value 0) never leaks into the average.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from experiments.common import REPO

SCENES = REPO / "configs" / "scenes"
SSIM_WINDOW_PX = 7  # skimage's default window (uniform weights)


def load_scene(name: str, **changes):
    """The scene configs/scenes/NAME.toml (or a path), with top-level fields replaced (`Scene.replace`)."""
    from peeropt import load_scene as _load

    p = Path(name)
    scene = _load(p if p.suffix else SCENES / f"{name}.toml")
    return scene.replace(**changes) if changes else scene


def capture(config: dict) -> tuple[int, float, tuple[int, int]]:
    """The capture an experiment config describes: (samples, aperture in metres, (width, height) in pixels)."""
    return int(config["samples"]), float(config["aperture_m"]), (int(config["width_px"]), int(config["height_px"]))


def render_config_scene(config: dict, motion: str = "horizontal"):
    """Render the config's scene with its capture: (scene, recording, ground truth, seconds spent rendering)."""
    import time

    from peeropt import simulate

    n, aperture, size = capture(config)
    t0 = time.perf_counter()
    scene = load_scene(config["scene"])
    rec, gt = simulate(scene, motion, samples=n, aperture=aperture, size=size, seed=int(config["seed"]))
    return scene, rec, gt, time.perf_counter() - t0


def with_foliage(scene, **changes):
    """The scene with fields of its foliage replaced (density, near_m, ...)."""
    import dataclasses

    return scene.replace(foliage=dataclasses.replace(scene.foliage, **changes))


def erode(mask: np.ndarray, radius: int) -> np.ndarray:
    """Boolean erosion by a (2 r + 1)^2 square; outside the image counts as False."""
    import cv2

    if radius <= 0:
        return mask.astype(bool)
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    padded = np.pad(mask.astype(np.uint8), radius)
    return cv2.erode(padded, k)[radius:-radius, radius:-radius].astype(bool)


def ssim(image: np.ndarray, reference: np.ndarray, mask: np.ndarray, data_range: float) -> float:
    """Mean SSIM of `image` against `reference` (H, W[, C]) over `mask` (H, W) eroded by the window radius."""
    from skimage.metrics import structural_similarity

    a = np.asarray(image, np.float64)
    b = np.asarray(reference, np.float64)
    if a.ndim == 3 and a.shape[-1] == 1:
        a, b = a[..., 0], b[..., 0]
    kw = {"channel_axis": -1} if a.ndim == 3 else {}
    _, smap = structural_similarity(b, a, data_range=data_range, full=True, win_size=SSIM_WINDOW_PX, **kw)
    if smap.ndim == 3:
        smap = smap.mean(axis=-1)
    m = erode(mask, SSIM_WINDOW_PX // 2)
    if not m.any():
        raise ValueError("no covered pixel is left for SSIM after eroding the mask by the window radius")
    return float(smap[m].mean())


def psnr(image: np.ndarray, reference: np.ndarray, mask: np.ndarray, data_range: float) -> float:
    """PSNR in dB of `image` against `reference` over the pixels of `mask` (H, W)."""
    a = np.asarray(image, np.float64)[mask]
    b = np.asarray(reference, np.float64)[mask]
    mse = float(np.mean((a - b) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(data_range**2 / mse)


# --------------------------------------------------------------------------------------- visibility model
# The statistical model is the library's (peeropt._planning.visibility): a target point is hidden in one view with
# probability D; N views over an aperture A see independent occluders (size s, depth z_o; focus z_f) only
# N_eff = min(N, 1 + A (1 - z_o / z_f) / s) times. The per-pixel visible fraction of the integral has mean 1 - D
# and variance D (1 - D) / N_eff. The share of points seen by at least one view, 1 - D ** N_eff, follows from
# the same independence assumption and is computed here.


def n_eff(samples, aperture_m, occluder_depth_m, focus_depth_m, occluder_size_m):
    """Effective number of independent views (`peeropt._planning.visibility.effective_views`), as numpy."""
    from peeropt import effective_views

    return np.asarray(effective_views(samples, aperture_m, occluder_size_m, occluder_depth_m, focus_depth_m),
                      np.float64)


def visible_mean(density):
    from peeropt import expected_visible_fraction

    return np.asarray(expected_visible_fraction(np.asarray(density, np.float32)), np.float64)


def visible_std(density, neff):
    """sqrt(D (1 - D) / N_eff) for a given N_eff (the square root of
    `peeropt._planning.visibility.visibility_variance`)."""
    d = np.asarray(density, np.float64)
    return np.sqrt(d * (1.0 - d) / np.asarray(neff, np.float64))


def seen_by_any(density, neff):
    """Probability that at least one of N_eff independent looks sees the point."""
    return 1.0 - np.asarray(density, np.float64) ** np.asarray(neff, np.float64)


def foliage_model_geometry(scene) -> tuple[float, float]:
    """(occluder depth z_o, occluder size s) of the model for a scene's foliage: the mean leaf-layer depth and
    the median leaf length (metres)."""
    fol = scene.foliage
    return float(np.mean(fol.depths_m)), float(fol.leaf_length_m)


# -------------------------------------------------------------------------------------------- outputs


def save_csv(rows: list[dict], path: Path) -> None:
    """Rows of equal keys as a CSV file, written atomically."""
    from peeropt import atomic_path

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    for r in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(buf.getvalue())


def display(image: np.ndarray, full_scale: float) -> np.ndarray:
    """An image (H, W, C) in the sensor's units as float [0, 1] for imshow: RGB stays RGB, one band is grey."""
    x = np.clip(np.asarray(image, np.float64) / full_scale, 0.0, 1.0)
    if x.ndim == 3 and x.shape[-1] == 1:
        return x[..., 0]
    return x[..., :3] if x.ndim == 3 else x


def show(ax, image: np.ndarray, title: str, full_scale: float, mask: np.ndarray | None = None) -> None:
    """One image panel; pixels outside `mask` (uncovered) are drawn black."""
    x = display(image, full_scale)
    if mask is not None:
        x = np.where(mask[..., None] if x.ndim == 3 else mask, x, 0.0)
    ax.imshow(x, cmap="gray" if x.ndim == 2 else None, vmin=0.0, vmax=1.0, interpolation="nearest")
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
