"""Occlusion masks: occluder scores in [-1, 1] (high = occluder) and the threshold ramp that makes them alpha.

Convention (docs/conventions.md): alpha 1 keeps a pixel, 0 drops it. The ramp with LB <= T <= UB gives alpha 1 at
or below LB, 0.5 at T, 0 at or above UB, linear in each piece.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Real

from .._errors import MaskError

__all__ = ["vdvi", "ramp", "depth_score", "vdvi_alpha", "depth_alpha", "check_masks", "parse_ramp"]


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
