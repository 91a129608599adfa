"""Procedural textures and occluder masks in texel space (numpy + OpenCV), for the evaluation scenes.

Every function takes a `numpy.random.Generator` and a texture size (rows, columns) and returns float32 arrays;
nothing here knows about cameras. Luminance textures lie in [0, 1] with their mean near 0.5 before the caller
scales their contrast.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["HARD_TEXTURES", "SMOOTH_TEXTURES", "luminance_texture", "shape_field", "fence_field", "blob_field",
           "lowpass_noise", "dot_texture"]

HARD_TEXTURES = ("checker", "text", "rects")
SMOOTH_TEXTURES = ("noise", "gradient")
BIG = np.float32(3.0e38)


def lowpass_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """White noise blurred by a Gaussian of `sigma` texels, normalised to zero mean and unit deviation."""
    h, w = shape
    # Blur a coarser grid and upsample for large sigmas (the result is the same band, much cheaper).
    k = max(1, int(sigma // 4))
    small = rng.standard_normal((h // k + 3, w // k + 3)).astype(np.float32)
    small = cv2.GaussianBlur(small, (0, 0), max(sigma / k, 0.5), borderType=cv2.BORDER_REFLECT)
    x = cv2.resize(small, ((w // k + 3) * k, (h // k + 3) * k), interpolation=cv2.INTER_CUBIC)[:h, :w]
    x = x - x.mean()
    return (x / max(float(x.std()), 1e-6)).astype(np.float32)


def _checker(rng, shape, cell: float) -> np.ndarray:
    h, w = shape
    a = rng.uniform(0, math.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    p = (xx * math.cos(a) + yy * math.sin(a)) / cell
    q = (-xx * math.sin(a) + yy * math.cos(a)) / cell
    ip, iq = np.floor(p).astype(np.int64), np.floor(q).astype(np.int64)
    parity = ((ip + iq) & 1).astype(np.float32)
    shade = rng.uniform(0.0, 0.35, size=64).astype(np.float32)[(ip * 7 + iq * 13) % 64]
    return 0.15 + 0.7 * parity * (1.0 - shade) + 0.15 * shade


def _text(rng, shape, cell: float) -> np.ndarray:
    h, w = shape
    img = np.full((h, w), int(rng.uniform(150, 230)), np.uint8)  # cv2.putText draws on 8-bit images only
    letters = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789#%&@"
    n = int(2.5 * h * w / (cell * cell * 12)) + 4
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_PLAIN)
    for _ in range(min(n, 20000)):
        s = "".join(rng.choice(list(letters), size=int(rng.integers(1, 6))))
        scale = float(cell * rng.uniform(0.6, 1.6) / 22.0)
        th = max(1, int(round(scale * rng.uniform(1.5, 3.5))))
        org = (int(rng.integers(-20, w)), int(rng.integers(0, h + 20)))
        cv2.putText(img, s, org, fonts[int(rng.integers(len(fonts)))], scale, int(rng.uniform(0, 90)), th,
                    cv2.LINE_8)
    return img.astype(np.float32) / 255.0


def _rects(rng, shape, cell: float) -> np.ndarray:
    h, w = shape
    img = np.full((h, w), rng.uniform(0.3, 0.7), np.float32)
    n = int(3.0 * h * w / (cell * cell * 4)) + 4
    for _ in range(min(n, 40000)):
        rw, rh = (float(cell * rng.uniform(0.5, 4.0)) for _ in range(2))
        x, y = rng.uniform(-rw, w), rng.uniform(-rh, h)
        cv2.rectangle(img, (int(x), int(y)), (int(x + rw), int(y + rh)), float(rng.uniform(0, 1)), -1)
    return img


def _noise(rng, shape, cell: float) -> np.ndarray:
    """Three octaves of low-pass noise, the finest a quarter of `cell` (no hard edges, detail down to a few
    texels so that focus is observable)."""
    fine = max(0.7, 0.25 * cell)
    x = lowpass_noise(rng, shape, fine) + 0.8 * lowpass_noise(rng, shape, fine * 3) \
        + 0.6 * lowpass_noise(rng, shape, fine * 9)
    return np.clip(0.5 + 0.15 * x, 0.0, 1.0)


def _gradient(rng, shape, cell: float) -> np.ndarray:
    h, w = shape
    a = rng.uniform(0, 2 * math.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = (xx * math.cos(a) + yy * math.sin(a)) / max(h, w)
    ramp = (ramp - ramp.min()) / max(float(np.ptp(ramp)), 1e-6)
    fine = max(0.7, 0.25 * cell)
    x = 0.2 + 0.6 * ramp + 0.07 * lowpass_noise(rng, shape, fine) + 0.05 * lowpass_noise(rng, shape, fine * 4)
    return np.clip(x, 0.0, 1.0).astype(np.float32)


_KINDS = {"checker": _checker, "text": _text, "rects": _rects, "noise": _noise, "gradient": _gradient}


def luminance_texture(rng: np.random.Generator, kind: str, shape: tuple[int, int], cell: float) -> np.ndarray:
    """A (rows, cols) float32 texture in [0, 1] of `kind` with features about `cell` texels across."""
    return _KINDS[kind](rng, shape, max(float(cell), 1.0)).astype(np.float32)


def shape_field(rng: np.random.Generator, kind: str, shape: tuple[int, int], size: tuple[float, float],
                expected_cover: float) -> np.ndarray:
    """The index of the first shape covering each texel (BIG where none): thresholding it at k keeps shapes
    0..k-1, so a quantile of the field gives any coverage exactly. `kind` is "leaves" (rotated ellipses),
    "branches" (thick polylines) or "mixed"; `size` the (min, max) shape length in texels (log-uniform);
    enough shapes are drawn to cover `expected_cover` of the texture about twice over."""
    h, w = shape
    lo, hi = max(size[0], 1.5), max(size[1], size[0], 1.5)
    mean_area = {"leaves": 0.35, "branches": 0.12, "mixed": 0.25}[kind] * (lo * hi)
    n = int(min(2.5 * -math.log(max(1e-3, 1.0 - expected_cover)) * h * w / mean_area + 20, 120000))
    field = np.full((h, w), BIG, np.float32)
    for k in range(n - 1, -1, -1):  # the lowest index is drawn last and wins
        length = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        cx, cy = rng.uniform(-length, w + length), rng.uniform(-length, h + length)
        if kind == "leaves" or (kind == "mixed" and rng.uniform() < 0.7):
            axes = (max(1, int(length / 2)), max(1, int(length * rng.uniform(0.25, 0.7) / 2)))
            cv2.ellipse(field, (int(cx), int(cy)), axes, float(rng.uniform(0, 180)), 0, 360, float(k), -1)
        else:
            pts, a = [(cx, cy)], rng.uniform(0, 2 * math.pi)
            for _ in range(int(rng.integers(1, 4))):
                a += rng.normal(0, 0.5)
                seg = length * rng.uniform(1.0, 3.0)
                pts.append((pts[-1][0] + seg * math.cos(a), pts[-1][1] + seg * math.sin(a)))
            th = max(1, int(length * rng.uniform(0.08, 0.25)))
            cv2.polylines(field, [np.array(pts, np.int32)], False, float(k), th)
    return field


def fence_field(rng: np.random.Generator, shape: tuple[int, int], spacing: float) -> np.ndarray:
    """Distance (texels) to the nearest bar of a grid (or, one time in three, of parallel bars) of `spacing`
    texels at a random angle: thresholding it at t gives bars 2 t wide."""
    h, w = shape
    a = rng.uniform(0, math.pi) if rng.uniform() < 0.5 else rng.choice([0.0, math.pi / 2, math.pi / 4])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    p = xx * math.cos(a) + yy * math.sin(a) + rng.uniform(0, spacing)
    q = -xx * math.sin(a) + yy * math.cos(a) + rng.uniform(0, spacing)
    dp = np.abs((p % spacing) - spacing / 2)
    dq = np.abs((q % (spacing * rng.uniform(0.7, 1.5))) - spacing / 2)
    field = np.minimum(spacing / 2 - dp, spacing / 2 - dq) if rng.uniform() < 2 / 3 else spacing / 2 - dp
    return field.astype(np.float32)


def blob_field(rng: np.random.Generator, shape: tuple[int, int], size: float) -> np.ndarray:
    """Low-pass noise of feature size `size` texels (random blobs where it is low)."""
    return lowpass_noise(rng, shape, max(size / 2.5, 1.0))


def dot_texture(rng: np.random.Generator, shape: tuple[int, int], spacing: float) -> np.ndarray:
    """Isolated Gaussian dots (sigma 1.2 texels) on black, about `spacing` texels apart (for geometry tests)."""
    h, w = shape
    img = np.zeros((h, w), np.float32)
    ys = np.arange(spacing / 2, h, spacing)
    xs = np.arange(spacing / 2, w, spacing)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    jitter = rng.uniform(-0.25 * spacing, 0.25 * spacing, size=(2,) + yy.shape)
    for y, x in zip((yy + jitter[0]).ravel(), (xx + jitter[1]).ravel()):
        img[min(int(y), h - 1), min(int(x), w - 1)] = 1.0
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    return img / max(float(img.max()), 1e-6)
