"""Robust integrals: the per-pixel median or trimmed mean of the views' samples instead of their mean.

An occluder that stays in a few views of a pixel pulls the mean towards it; the median, or a mean after
dropping the lowest and highest `trim` fraction of the samples, ignores it while it is a minority of the views.

Every view pixel's samples are gathered from all N images (the points path's geometry and the same bilinear
taps), sorted along the image axis and reduced. The view is processed in tiles of `tile_rows` rows, so memory
is O(tile_rows x Wv x N x C), not O(Hv x Wv x N x C).

A sample counts when its blended alpha is at least 1/2 (without masks: when the point is inside the image and
in front of it); its value is the alpha-normalised bilinear sample. The output weight is the number of samples
that counted; a pixel with none has value 0 and weight 0, as for the mean.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Float

from .xla import sample_image

__all__ = ["REDUCTIONS", "robust_sums", "reduce_sorted"]

REDUCTIONS = ("mean", "median", "trimmed")
MIN_ALPHA = 0.5  # a sample counts when its blended alpha reaches this


def reduce_sorted(values, valid, reduce: str, trim: float | Float[ArrayLike, ""]):
    """Median or trimmed mean over axis 0 of `values` (N, ...) where `valid` (N, ...) holds.

    Returns (reduced (...), count (...)): 0 where no sample is valid.
    """
    n = values.shape[0]
    big = jnp.asarray(jnp.finfo(values.dtype).max, values.dtype)
    s = jnp.sort(jnp.where(valid, values, big), axis=0)  # valid samples first, ascending
    k = jnp.sum(valid, axis=0).astype(jnp.int32)
    if reduce == "median":
        lo = jnp.clip((k - 1) // 2, 0, n - 1)
        hi = jnp.clip(k // 2, 0, n - 1)
        pick = lambda i: jnp.take_along_axis(s, i[None], axis=0)[0]  # noqa: E731
        out = 0.5 * (pick(lo) + pick(hi))
    else:
        drop = jnp.floor(trim * k.astype(values.dtype)).astype(jnp.int32)
        rank = lax.broadcasted_iota(jnp.int32, s.shape, 0)
        keep = (rank >= drop[None]) & (rank < (k - drop)[None])
        total = jnp.sum(jnp.where(keep, s, 0.0), axis=0)
        out = total / jnp.maximum(k - 2 * drop, 1).astype(values.dtype)
    return jnp.where(k > 0, out, 0.0), k.astype(values.dtype)


def _samples(src, packed_channels, maps, pts, hit, width, height, alpha, dtype):
    """(values (N, C, ...), valid (N, ...)) of every image at the view-frame points `pts` (..., 3)."""
    coords = tuple(pts[..., j] for j in range(3))

    def one(i):
        vals, w, inside = sample_image(src[i], packed_channels, maps[i], coords, hit, width, height,
                                       None if alpha is None else alpha[i], dtype, False)
        good = inside & (w >= MIN_ALPHA)
        return jnp.stack([c / jnp.where(good, w, 1.0) for c in vals]), good

    return jax.vmap(one)(jnp.arange(maps.shape[0]))


def robust_sums(src, packed_channels: int, width: int, height: int, maps, pts, hit, alpha, *, reduce: str,
                trim: float | Float[ArrayLike, ""] = 0.2, tile_rows: int = 16, dtype=jnp.float32):
    """(image (Hv, Wv, C), weight (Hv, Wv)) of the `reduce` ("median" | "trimmed") of every view pixel's samples.

    Args:
        src: (N, H * W) packed pixels or (N, H * W, C) values (`xla.pack_pixels` / the integrator's source).
        maps: (N, 3, 4) point maps (`xla.point_maps`); pts: (Hv, Wv, 3) view-frame surface points; hit:
            (Hv, Wv) whether the view's ray meets the surface in front of it.
        alpha: (N, H * W) alpha or None.
        trim: the fraction of the samples dropped at each end by "trimmed" (0 <= trim < 0.5).
        tile_rows: view rows per step.
    """
    hv, wv = hit.shape
    rows = -(-hv // tile_rows) * tile_rows
    pad = rows - hv
    pts_p = jnp.pad(pts, ((0, pad), (0, 0), (0, 0)))
    hit_p = jnp.pad(hit, ((0, pad), (0, 0)))
    tiles = rows // tile_rows

    def tile(t):
        p = lax.dynamic_slice_in_dim(pts_p, t * tile_rows, tile_rows, axis=0)
        h = lax.dynamic_slice_in_dim(hit_p, t * tile_rows, tile_rows, axis=0)
        values, valid = _samples(src, packed_channels, maps, p, h, width, height, alpha, dtype)
        out, count = reduce_sorted(values, valid[:, None], reduce, trim)  # (C, rows, Wv), (1, rows, Wv)
        return jnp.moveaxis(out, 0, -1), count[0]

    image, weight = lax.map(tile, jnp.arange(tiles))
    image = image.reshape(rows, wv, -1)[:hv]
    return image, weight.reshape(rows, wv)[:hv]
