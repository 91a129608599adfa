"""Occlusion masks: occluder scores in [-1, 1] (high = occluder) and the threshold ramp that makes them alpha.

Convention (docs/conventions.md): alpha 1 keeps a pixel, 0 drops it. The ramp with LB <= T <= UB gives alpha 1 at
or below LB, 0.5 at T, 0 at or above UB, linear in each piece.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from .._errors import MaskError

__all__ = ["vdvi", "ramp", "depth_score", "vdvi_alpha", "depth_alpha", "check_masks", "parse_ramp", "image_fixed_mask",
           "apply_static_mask"]


def vdvi(rgb: Real[ArrayLike, "... c"]) -> Float[Array, ...]:
    """Visible-band difference vegetation index (2G - R - B) / (2G + R + B) of RGB pixels (..., >= 3).

    Values lie in [-1, 1]; vegetation is high. Black pixels (R = G = B = 0) score 0.
    """
    rgb = jnp.asarray(rgb)
    if rgb.shape[-1] < 3:
        raise MaskError(f"VDVI needs RGB images (3 or more channels), got {rgb.shape[-1]} channel(s)")
    x = rgb.astype(jnp.float32) if not jnp.issubdtype(rgb.dtype, jnp.floating) else rgb
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    den = 2 * g + r + b
    ok = den > 0
    # Double where: 0/0 on black pixels would be NaN in value and gradient.
    return jnp.where(ok, (2 * g - r - b) / jnp.where(ok, den, 1.0), 0.0)


def ramp(score: Real[ArrayLike, ...], T: float, LB: float, UB: float) -> Float[Array, ...]:
    """Alpha from an occluder score: 1 at or below LB, 0.5 at T, 0 at or above UB, linear in between."""
    if not (LB <= T <= UB):
        raise MaskError(f"ramp thresholds must satisfy LB <= T <= UB, got T={T}, LB={LB}, UB={UB}")
    s = jnp.asarray(score)
    lo = 1.0 - 0.5 * (s - LB) / max(T - LB, 1e-12)
    hi = 0.5 - 0.5 * (s - T) / max(UB - T, 1e-12)
    a = jnp.where(s <= T, lo, hi)
    a = jnp.where(s <= LB, 1.0, jnp.where(s >= UB, 0.0, a))
    if LB == T == UB:
        a = jnp.where(s < T, 1.0, jnp.where(s > T, 0.0, 0.5))
    return jnp.clip(a, 0.0, 1.0)


def depth_score(depth: Real[ArrayLike, "n h w"]) -> Float[Array, "n h w"]:
    """Occluder score from depth maps (N, H, W): each image normalised to [-1, 1], nearest = +1.

    Non-finite or non-positive depths (no measurement) score -1 (kept).
    """
    d = jnp.asarray(depth, jnp.float32)
    good = jnp.isfinite(d) & (d > 0)
    big = jnp.finfo(jnp.float32).max
    dmin = jnp.min(jnp.where(good, d, big), axis=(-2, -1), keepdims=True)
    dmax = jnp.max(jnp.where(good, d, -big), axis=(-2, -1), keepdims=True)
    span = jnp.where(dmax > dmin, dmax - dmin, 1.0)
    s = 1.0 - 2.0 * (jnp.where(good, d, dmax) - dmin) / span
    return jnp.where(good, s, -1.0)


def vdvi_alpha(images, T: float, LB: float, UB: float) -> Float[Array, "n h w"]:
    """Alpha masks (N, H, W) from RGB images (N, H, W, >= 3) through VDVI and the ramp."""
    return ramp(vdvi(images), T, LB, UB)


def depth_alpha(depth, T: float, LB: float, UB: float) -> Float[Array, "n h w"]:
    """Alpha masks (N, H, W) from depth maps through `depth_score` and the ramp."""
    return ramp(depth_score(depth), T, LB, UB)


def check_masks(alpha, names=None) -> None:
    """Raise MaskError naming every image whose alpha removes all of its pixels."""
    a = np.asarray(alpha)
    empty = np.flatnonzero(a.reshape(a.shape[0], -1).max(axis=1) <= 0)
    if empty.size:
        label = (lambda i: f"{i} ({names[i]})") if names is not None else str
        listed = ", ".join(label(int(i)) for i in empty[:10]) + (" ..." if empty.size > 10 else "")
        raise MaskError(
            f"{empty.size} mask(s) remove every pixel of their image: {listed}; loosen the thresholds or drop "
            "these images"
        )


def parse_ramp(text: str) -> tuple[float, float, float]:
    """Parse 'T,LB,UB' (command line) into three floats in [-1, 1] with LB <= T <= UB."""
    try:
        T, LB, UB = (float(x) for x in text.split(","))
    except ValueError:
        raise MaskError(f"expected three numbers T,LB,UB, got '{text}'") from None
    for name, v in (("T", T), ("LB", LB), ("UB", UB)):
        if not -1.0 <= v <= 1.0:
            raise MaskError(f"ramp {name}={v} is outside [-1, 1]")
    if not LB <= T <= UB:
        raise MaskError(f"ramp thresholds must satisfy LB <= T <= UB, got T={T}, LB={LB}, UB={UB}")
    return T, LB, UB


def image_fixed_mask(images: np.ndarray, *, noise: float | None = None, min_contrast: float = 4.0,
                     max_motion: float = 0.15, dilate: int = 1) -> np.ndarray:
    """(H, W) bool: pixels whose content does not move between the views (image-fixed content).

    A burnt-in date stamp, a watermark's edges, dead or hot pixels and dirt on the lens stay at one pixel
    while the scene moves across the image. Such content is sharp in the plain mean of the images and nearly
    constant across them; the scene's own texture moves, so it is blurred in the mean and varies across the
    views roughly as its gradient times its displacement. A pixel is image-fixed when the mean image's gradient
    magnitude `g` (Sobel / 8, per pixel) exceeds `min_contrast` noise levels and the standard deviation across
    the views is below `max_motion * g + noise` (content moving less than about `max_motion` pixels r.m.s.).
    The result is dilated by `dilate` pixels (the edges' neighbours).

    Content at infinity seen by cameras that only translate does not move either: it is flagged too, and it is
    also where no focal distance can be told apart from another.

    Args:
        images: (N, H, W) or (N, H, W, C) pixels of any real type (N >= 3; channels are averaged).
        noise: per-view noise standard deviation in the images' units; None: from the images (the median
            absolute deviation of the finest diagonal Haar coefficients of the first image).
        min_contrast, max_motion, dilate: as above.

    Raises:
        MaskError: fewer than 3 images.
    """
    import cv2

    x = np.asarray(images)
    if x.ndim not in (3, 4) or x.shape[0] < 3:
        raise MaskError(f"image-fixed content needs at least 3 images of shape (N, H, W[, C]), got {x.shape}")
    n = x.shape[0]
    total = np.zeros(x.shape[1:3], np.float64)
    squares = np.zeros_like(total)
    for i in range(n):  # one image at a time: no float copy of the whole recording
        im = x[i].astype(np.float64)
        im = im.mean(-1) if im.ndim == 3 else im
        total += im
        squares += im * im
    mean = total / n
    std = np.sqrt(np.maximum(squares / n - mean * mean, 0.0))
    if noise is None:
        noise = _haar_noise(np.asarray(x[0], np.float64).mean(-1) if x.ndim == 4 else np.asarray(x[0], np.float64))
    noise = max(float(noise), 1e-6 * max(float(np.max(np.abs(mean))), 1.0))
    m32 = mean.astype(np.float32)
    g = np.hypot(cv2.Sobel(m32, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(m32, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    fixed = (g > min_contrast * noise) & (std < max_motion * g + noise)
    if dilate > 0 and fixed.any():
        k = np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8)
        fixed = cv2.dilate(fixed.astype(np.uint8), k) > 0
    return fixed


def _haar_noise(img: np.ndarray) -> float:
    """Noise standard deviation of one image: Donoho's MAD of its finest diagonal Haar coefficients."""
    h, w = (img.shape[0] // 2) * 2, (img.shape[1] // 2) * 2
    a = img[:h:2, :w:2] - img[1:h:2, :w:2] - img[:h:2, 1:w:2] + img[1:h:2, 1:w:2]
    return float(np.median(np.abs(a / 2.0)) / 0.6745) if a.size else 0.0


def apply_static_mask(masks: np.ndarray | None, static: np.ndarray, n: int, shape: tuple[int, int],
                      what: str = "static mask") -> np.ndarray:
    """Per-image alpha (N, H, W) float32: the recording's `masks` (None: all 1) times one (H, W) alpha applied to
    every image (1 keep, 0 drop; a bool array: True keeps).

    Raises:
        MaskError: the static mask's size differs from the images', it is not finite, or it drops every pixel.
    """
    s = np.asarray(static)
    if s.ndim == 3 and s.shape[-1] == 1:
        s = s[..., 0]
    if s.shape != tuple(shape):
        raise MaskError(f"{what}: size {s.shape[1] if s.ndim > 1 else '?'} x {s.shape[0]} (W x H) does not match "
                        f"the images' {shape[1]} x {shape[0]}")
    s = s.astype(np.float32)
    if not np.all(np.isfinite(s)):
        raise MaskError(f"{what}: holds non-finite values")
    if not np.any(s > 0):
        raise MaskError(f"{what}: drops every pixel (all zero)")
    base = np.ones((n, *shape), np.float32) if masks is None else np.asarray(masks, np.float32)
    return base * np.clip(s, 0.0, 1.0)[None]
