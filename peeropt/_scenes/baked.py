"""The baked scene that the tracer reads: per-surface textures packed one 32-bit word per texel, leaf layers as
code textures, the fence and the ducts (`SceneModel`, made by `peeropt._scenes.bake.build_scene_model`), and the
per-pixel labels of what a pixel sees (`LABELS`).

Units: metres in the world frame (the centre camera's frame, OpenCV axes).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, UInt32

__all__ = ["LABELS", "Packed", "SurfaceTexture", "LeafLayers", "FenceModel", "DuctRow", "SceneModel"]


# Per-pixel labels of what a pixel sees.
LABELS = {"sky": 0, "target": 1, "backdrop": 2, "ground": 3, "leaf": 4, "fence": 5}
_SKY, _TARGET, _BACKDROP, _GROUND, _LEAF, _FENCE = range(6)

OVERSAMPLE = 1.5  # texels per pixel footprint of the centre camera
MAX_TEXELS = 2_500_000  # per surface texture (the texel grows beyond this)
_NO_LEAF = 2.0  # min-u value of a texel no leaf candidate covers (u0 < 1 always)
_LIGHT = np.array([-0.35, -0.55, -0.75]) / np.linalg.norm([-0.35, -0.55, -0.75])  # towards the light


class Packed(eqx.Module):
    """Values in [0, 1] of C channels packed into uint32 words (a CPU gathers one scalar word far faster than a
    row of floats): channel c is bits [shift, shift + bits) of word `layout[c][0]`."""

    words: UInt32[Array, "nw ..."]
    layout: tuple[tuple[int, int, int], ...] = eqx.field(static=True)

    def at(self, index) -> Float[Array, "*index c"]:
        """Unpacked float32 channels of the entries at integer `index` (any shape)."""
        got = [w.reshape(-1).at[index].get(mode="promise_in_bounds") for w in self.words]
        return _unpack(got, self.layout)


def _pack(values: np.ndarray, bits: int) -> Packed:
    """Pack (..., C) values in [0, 1] at `bits` (8 or 16) per channel."""
    v = np.clip(np.asarray(values, np.float64), 0.0, 1.0)
    per_word = 32 // bits
    c = v.shape[-1]
    nw = -(-c // per_word)
    words = np.zeros((nw,) + v.shape[:-1], np.uint32)
    layout = []
    for ch in range(c):
        w, shift = ch // per_word, (ch % per_word) * bits
        q = np.round(v[..., ch] * ((1 << bits) - 1)).astype(np.uint32)
        words[w] |= q << np.uint32(shift)
        layout.append((w, shift, bits))
    return Packed(jnp.asarray(words), tuple(layout))


def _unpack(words, layout):
    return jnp.stack([((words[w] >> shift) & ((1 << b) - 1)).astype(jnp.float32) * (1.0 / ((1 << b) - 1))
                      for w, shift, b in layout], axis=-1)


class SurfaceTexture(eqx.Module):
    """A baked surface: texel (row j, column i) is centred at surface coordinates origin + (i, j) * texel.

    `texels` packs the rendered bands and, for bounded targets, a last coverage channel.
    """

    texels: Packed
    origin: Float[Array, " 2"]
    texel: Float[Array, ""]


class LeafLayers(eqx.Module):
    """K fronto-parallel leaf layers.

    The candidates of each layer are numbered by increasing presence value u0 (their rank). `codes` holds per
    texel the lowest rank of the candidates covering it (-1 = none), so one integer gives both whether the
    texel is hidden (rank < the layer's `present` count: exactly the candidates with u0 < p) and its colour.
    """

    codes: Int[Array, "k ht wt"]
    origin: Float[Array, "k 2"]
    texel: Float[Array, " k"]
    depth: Float[Array, " k"]
    offsets: Int[Array, " k"]  # first entry of each layer in `u0` and `spectra`
    u0: Float[Array, " b"]  # presence values, increasing within each layer
    spectra: Packed  # (b,) entries of the rendered bands
    present: Int[Array, " k"]  # candidates of each layer with u0 < probability
    probability: Float[Array, ""]  # the calibrated presence threshold p


class FenceModel(eqx.Module):
    """Straight bars in the plane z = depth: for each family with unit normal n, bar centres at n.(x, y) =
    offset + k * spacing."""

    depth: Float[Array, ""]
    width: Float[Array, ""]
    spacing: Float[Array, ""]
    offset: Float[Array, ""]
    normals: Float[Array, "f 2"]
    spectrum: Float[Array, " c"]


class DuctRow(eqx.Module):
    """`count` cylinders of `radius` whose axes lie at depth front + radius, spaced `spacing` across."""

    front: Float[Array, ""]
    radius: Float[Array, ""]
    spacing: Float[Array, ""]
    count: int = eqx.field(static=True)
    vertical: bool = eqx.field(static=True)


class SceneModel(eqx.Module):
    """Everything the renderer needs: baked textures, layer geometry, sensor settings (a pytree)."""

    target: SurfaceTexture
    target_depth: Float[Array, ""]
    ducts: DuctRow | None
    backdrop: SurfaceTexture | None
    backdrop_depth: Float[Array, ""] | None
    ground: SurfaceTexture | None
    ground_height: Float[Array, ""] | None
    leaves: LeafLayers | None
    fence: FenceModel | None
    sky: Float[Array, " c"]
    exposure: Float[Array, ""]
    noise_std: Float[Array, ""]
    seed: Int[Array, ""]
    channels: tuple[int, ...] = eqx.field(static=True)  # rendered bands (indices into R, G, B, NIR, thermal)
    dtype: str = eqx.field(static=True)
    bounded: bool = eqx.field(static=True)
    noisy: bool = eqx.field(static=True)
    # Occluders from far to near: ("fence", 0) or ("leaf", k); painted in this order, the nearest wins.
    occluder_order: tuple[tuple[str, int], ...] = eqx.field(static=True)

    def with_probability(self, p: float) -> SceneModel:
        """The model with leaf candidates of u0 < p present (p concrete)."""
        lv = self.leaves
        u0, off = np.asarray(lv.u0), np.append(np.asarray(lv.offsets), lv.u0.shape[0])
        present = [int(np.sum(u0[off[k] : off[k + 1]] < p)) for k in range(len(off) - 1)]
        lv = eqx.tree_at(lambda x: (x.present, x.probability), lv,
                         (jnp.asarray(present, jnp.int32), jnp.asarray(p, jnp.float32)))
        return eqx.tree_at(lambda m: m.leaves, self, lv)
