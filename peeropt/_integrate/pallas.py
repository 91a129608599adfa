"""A Pallas (Triton) kernel for the planar integral on a GPU: one program per block of output pixels loops over
all images, keeping the sums in registers, so each image is read once per block from cache and the output is
written once. Forward only (no gradients): `integrate` takes it only for concrete inputs, and every traced or
differentiated call runs the XLA samplers of `_kernels`.

Same arithmetic as `_kernels.accumulate` with plane maps: homography per image, the front test, the hull of
pixel centres, bilinear taps of packed uint8 pixels (docs/conventions.md). Two forms: the general one (each
pixel's own homography, divide, weights and four gathered taps) and, for maps that are pure translations
(`shift=True`, the parallel cameras of a sideways peering sweep), that of `_kernels.accumulate_shift`: one
offset and one set of weights per image, taps at the pixel's neighbours. Either can blend with 8-bit
fixed-point weights (`fixed=True`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

__all__ = ["FIXED_MAX_IMAGES", "MAX_WORDS", "available", "plane_sums"]

# The kernel addresses the packed words of every image with int32 indices (and the last taps one row and
# column beyond a pixel): more words than this would wrap around.
MAX_WORDS = 2**31 - 1 - 2**16

# Images whose fixed-point sums (at most 255 * 256 each) fit the kernel's 32-bit unsigned accumulators.
FIXED_MAX_IMAGES = (2**32 - 1) // (255 * 256)


def available(src, packed_channels: int, alpha) -> bool:
    """Whether the kernel applies: a GPU, packed uint8 pixels, no masks, at most `MAX_WORDS` pixels in all."""
    return (jax.default_backend() == "gpu" and packed_channels > 0 and alpha is None and src.ndim == 2
            and src.size <= MAX_WORDS)


@functools.partial(jax.jit, static_argnames=("channels", "width", "height", "view_width", "view_height", "block",
                                             "unroll", "tile", "num_warps", "masked", "layers_per_program", "fixed",
                                             "shift", "ablate", "interpret"))
def plane_sums(src, maps, hit, *, channels: int, width: int, height: int, view_width: int, view_height: int,
               block: int = 256, unroll: int = 2, tile: tuple[int, int] | None = (16, 32), num_warps: int | None = None,
               masked: bool = False, layers_per_program: int = 1, fixed: bool = False, shift: bool = False,
               ablate: tuple[str, ...] = (), interpret: bool = False):
    """(tuple of C sums, weight sum), each (Hv, Wv), of packed images `src` (N, H * W) under plane `maps`
    (N, 4, 3) for the view pixels where `hit` (Hv, Wv) is true.

    A focal stack runs as one kernel: `maps` (K, N, 4, 3) and `hit` (K, Hv, Wv) give sums of shape (K, Hv, Wv),
    the layers being one axis of the launch grid.

    Args:
        block: output pixels per program (consecutive pixels in row-major order), when `tile` is None.
        unroll: images per loop step (independent gathers in flight together).
        tile: (rows, columns) of a 2D block of output pixels per program (powers of two), or None for 1D blocks
            of `block` pixels: vertically adjacent output pixels share source rows, which then stay in the
            program's cache (on an H100, 10 layers: 17.9 ms with 16 x 32 tiles, 19.9 ms with 256-pixel rows).
        num_warps: Triton warps per program (None: Triton's default).
        masked: masked loads of the taps of covered samples instead of clamping every sample's coordinates
            (the same sums, fewer instructions per sample).
        layers_per_program: layers of a focal stack one program sums together (its tile of every image is read
            once for all of them; the layers' sample positions lie close together), when `tile` is set.
        fixed: 8-bit fixed-point bilinear weights, as a GPU's texture units filter: the four weights are
            integers summing to 256, two channels of a packed word are blended at once in the 16-bit halves of
            one integer, and the sums are integers (exact, divided by 256 at the end). Each sample then differs
            from the float blend by less than 2 / 256 of its taps' range (1.6 / 256 at most over 2 million
            random samples: 1.5 grey levels where neighbouring taps are 255 apart; means over the views differ
            far less). At most `FIXED_MAX_IMAGES` images.
        shift: the maps are pure translations (`xla.is_shift`, checked by the caller): each image's offset and
            blend weights are the same for every pixel, as in `xla.accumulate_shift` (whose coverage and float
            arithmetic this reproduces), so no pixel computes coordinates, a divide or weights of its own, and
            the taps are rows of neighbouring words.
        ablate: for profiling only, stages left out (the sums are then wrong): "unpack" (channel 0 alone is
            unpacked and blended, its sum written to every channel), "taps" (one tap instead of four),
            "divide" (no perspective divide), "loop" (no image loop: image 0 alone).

    Its length: the kernel is defined inside, closing over the static sizes and options that Pallas needs at
    trace time.
    """
    layered = maps.ndim == 4
    maps4 = maps if layered else maps[None]
    hit3 = hit if layered else hit[None]
    k_layers, n = maps4.shape[0], src.shape[0]
    npix = view_width * view_height
    flat = src.reshape(-1)
    maps_flat = maps4.reshape(-1).astype(jnp.float32)
    hit_flat = hit3.reshape(-1).astype(jnp.int32)
    group = 1 if tile is None else max(1, min(int(layers_per_program), k_layers))
    if tile is None:
        grid = (k_layers, pl.cdiv(npix, block))
    else:
        th, tw = tile
        grid = (pl.cdiv(k_layers, group), pl.cdiv(view_height, th), pl.cdiv(view_width, tw))
    stages = {"loop"} if shift else {"divide", "loop"} if fixed else {"unpack", "taps", "divide", "loop"}
    unknown = set(ablate) - stages
    if unknown:
        raise ValueError(f"unknown ablate stages {sorted(unknown)}" + (" with shift=True" if shift else
                                                                         " with fixed=True" if fixed else ""))
    if src.size > MAX_WORDS:
        raise ValueError(f"the kernel indexes at most {MAX_WORDS} pixels with int32, got {src.size} "
                         f"({n} images of {width} x {height})")
    if fixed and n > FIXED_MAX_IMAGES:
        raise ValueError(f"fixed=True sums at most {FIXED_MAX_IMAGES} images exactly, not {n}")
    n_loop = 1 if "loop" in ablate else n

    def kernel(src_ref, maps_ref, hit_ref, *out_refs):
        """One program: a block (or tile) of output pixels of `group` layers, every image's four taps in turn.
        Its length is the kernel's: sample coordinates, taps, unpacking and the blend in one body, so that
        Triton keeps every intermediate in registers."""
        if tile is None:
            p = pl.program_id(1) * block + jnp.arange(block, dtype=jnp.int32)
            live = p < npix
            pc = jnp.minimum(p, npix - 1)
            rci, cci = pc // view_width, pc % view_width
            uo, vo = cci.astype(jnp.float32), rci.astype(jnp.float32)
            shape = (block,)
        else:
            rows = pl.program_id(1) * th + jnp.arange(th, dtype=jnp.int32)[:, None]
            cols = pl.program_id(2) * tw + jnp.arange(tw, dtype=jnp.int32)[None, :]
            live = (rows < view_height) & (cols < view_width)
            rc = jnp.minimum(rows, view_height - 1)
            cc = jnp.minimum(cols, view_width - 1)
            pc = rc * view_width + cc
            cci, rci = jnp.broadcast_to(cc, (th, tw)), jnp.broadcast_to(rc, (th, tw))
            uo, vo = cci.astype(jnp.float32), rci.astype(jnp.float32)
            shape = (th, tw)
        # The program's layers (the last group's spare slots repeat the last layer and are not stored).
        layers = [jnp.minimum(pl.program_id(0) * group + g, k_layers - 1) for g in range(group)]
        seen = [hit_ref[layer * npix + pc] > 0 for layer in layers]
        bases = [layer * (n * 12) for layer in layers]

        def sample_shift(i, acc, live_image, g):
            # The map's translation (`xla.accumulate_shift`): integer offset and fractions for the whole image.
            m2, m5, m8 = (maps_ref[bases[g] + i * 12 + k] for k in (2, 5, 8))
            tx, ty = m2 / m8, m5 / m8
            fx, fy = jnp.floor(tx), jnp.floor(ty)
            fu, fv = tx - fx, ty - fy
            x = cci + jnp.clip(fx, -view_width - 1.0, width + 1.0).astype(jnp.int32)
            y = rci + jnp.clip(fy, -view_height - 1.0, height + 1.0).astype(jnp.int32)
            # Columns 0 .. W - 2 are valid, and W - 1 only when fu == 0 (its right tap then has weight 0 and is
            # read at the same pixel), likewise rows.
            right, down = (fu > 0).astype(jnp.int32), (fv > 0).astype(jnp.int32)
            inside = (seen[g] & live_image & (x >= 0) & (x <= width - 1 - right) & (y >= 0)
                      & (y <= height - 1 - down))
            i00 = i * (width * height) + y * width + x
            offsets = (0, right, down * width, right + down * width)
            if masked:
                taps = [plt.load(src_ref.at[i00 + o], mask=inside, other=0) for o in offsets]
            else:
                i00 = jnp.where(inside, i00, 0)
                taps = [src_ref[i00 + o] for o in offsets]
            if fixed:
                return fixed_blend(taps, fixed_weights(fu, fv), inside, acc)
            return float_blend(taps, fu, fv, inside, acc)

        def sample(i, acc, live_image, g):
            if shift:
                return sample_shift(i, acc, live_image, g)
            m = [maps_ref[bases[g] + i * 12 + k] for k in range(12)]
            x = m[0] * uo + m[1] * vo + m[2]
            y = m[3] * uo + m[4] * vo + m[5]
            ok = seen[g] & live_image & (m[9] * uo + m[10] * vo + m[11] > 0)
            if "divide" in ablate:
                u, v = x, y
            else:
                z = m[6] * uo + m[7] * vo + m[8]
                rz = 1.0 / jnp.where(ok, z, 1.0)
                u, v = x * rz, y * rz
            inside = ok & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
            if not masked:
                u = jnp.where(inside, u, 0.0)
                v = jnp.where(inside, v, 0.0)
                u0 = jnp.clip(jnp.floor(u), 0.0, width - 2.0)
                v0 = jnp.clip(jnp.floor(v), 0.0, height - 2.0)
            else:
                u0 = jnp.minimum(jnp.floor(u), width - 2.0)
                v0 = jnp.minimum(jnp.floor(v), height - 2.0)
            fu, fv = u - u0, v - v0
            i00 = i * (width * height) + v0.astype(jnp.int32) * width + u0.astype(jnp.int32)
            offsets = (0,) if "taps" in ablate else (0, 1, width, width + 1)
            if not masked:
                taps = [src_ref[i00 + o] for o in offsets]
            else:
                taps = [plt.load(src_ref.at[i00 + o], mask=inside, other=0) for o in offsets]
            if len(taps) == 1:
                taps = taps * 4
            if fixed:
                return fixed_blend(taps, fixed_weights(fu, fv), inside, acc)
            return float_blend(taps, fu, fv, inside, acc)

        def float_blend(taps, fu, fv, inside, acc):
            mf = inside.astype(jnp.float32)
            out = []
            for c in range(1 if "unpack" in ablate else channels):
                a, b, cc_, d = (((lax.shift_right_logical(t, jnp.int32(8 * c))) & 255).astype(jnp.float32)
                                for t in taps)
                top = a + fu * (b - a)
                bottom = cc_ + fu * (d - cc_)
                val = top + fv * (bottom - top)
                out.append(acc[c] + (jnp.where(inside, val, 0.0) if masked else val * mf))
            if "unpack" in ablate:
                out = out * channels
            out.append(acc[channels] + mf)
            return tuple(out)

        def fixed_weights(fu, fv):
            # Integer weights summing to 256, each rounded (none is negative).
            fu8 = (fu * 256.0 + 0.5).astype(jnp.int32).astype(jnp.uint32)
            fv8 = (fv * 256.0 + 0.5).astype(jnp.int32).astype(jnp.uint32)
            w11 = (fu8 * fv8 + jnp.uint32(128)) >> 8
            return jnp.uint32(256) + w11 - fu8 - fv8, fu8 - w11, fv8 - w11, w11

        def fixed_blend(taps, weights, inside, acc):
            # The words' bytes 0 and 2 blend in the two 16-bit halves of one integer, bytes 1 and 3 in another
            # (255 * 256 fits in a half).
            words = [t.astype(jnp.uint32) for t in taps]
            halves = []
            for j in range(min(2, channels)):
                lanes = [(w >> (8 * j)) & jnp.uint32(0x00FF00FF) for w in words]
                total = lanes[0] * weights[0] + lanes[1] * weights[1] + lanes[2] * weights[2] + lanes[3] * weights[3]
                halves.append(jnp.where(inside, total, jnp.uint32(0)))
            out = [acc[c] + ((halves[c % 2] >> (16 * (c // 2))) & jnp.uint32(0xFFFF)) for c in range(channels)]
            out.append(acc[channels] + inside.astype(jnp.uint32))
            return tuple(out)

        def body(j, accs):
            # `unroll` images per step: independent gathers the GPU can keep in flight together; within an
            # image, the program's layers one after the other (their taps lie close together in the image).
            accs = list(accs)
            for k in range(unroll):
                i = j * unroll + k
                for g in range(group):
                    accs[g] = sample(jnp.minimum(i, n_loop - 1), accs[g], i < n_loop, g)
            return tuple(accs)

        acc_type = jnp.uint32 if fixed else jnp.float32
        init = tuple(tuple(jnp.zeros(shape, acc_type) for _ in range(channels + 1)) for _ in range(group))
        sums = lax.fori_loop(0, pl.cdiv(n_loop, unroll), body, init)
        if fixed:
            sums = tuple(tuple(a.astype(jnp.float32) * (1.0 / 256.0) for a in g[:-1]) + (g[-1].astype(jnp.float32),)
                         for g in sums)
        for g in range(group):
            layer = pl.program_id(0) * group + g
            for ref, s in zip(out_refs, sums[g]):
                if tile is None:
                    plt.store(ref.at[layer, pl.ds(pl.program_id(1) * block, block)], s, mask=live)
                else:
                    plt.store(ref.at[jnp.minimum(layer, k_layers - 1), pl.ds(pl.program_id(1) * th, th),
                                     pl.ds(pl.program_id(2) * tw, tw)], s, mask=live & (layer < k_layers))

    out_dims = (k_layers, npix) if tile is None else (k_layers, view_height, view_width)
    out_shape = tuple(jax.ShapeDtypeStruct(out_dims, jnp.float32) for _ in range(channels + 1))
    params = {} if num_warps is None else {"compiler_params": plt.CompilerParams(num_warps=num_warps)}
    outs = pl.pallas_call(kernel, out_shape=out_shape, grid=grid, interpret=interpret, name="peeropt_plane_sums",
                          **params)(flat, maps_flat, hit_flat)
    outs = [o.reshape(k_layers, view_height, view_width) for o in outs]
    if not layered:
        outs = [o[0] for o in outs]
    return tuple(outs[:-1]), outs[-1]
