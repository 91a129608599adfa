"""The CPU integrator for concrete planar integrals: a numba kernel over host arrays, on every core.

The arithmetic is that of `xla.accumulate` with plane maps, in float32 and in the same order (multiply-adds
fused as XLA's CPU code fuses them), so both find the same coverage and the sums differ only by the rounding of
the blends: for view pixel (u, v) and image i, `(x, y, z, front) = M_i (u, v, 1)` row by row as
`(m2 + m0 u) + m1 v`; the view's ray must meet the plane in front of it (`hit`) and `front > 0`; the image
pixel `(x * (1 / z), y * (1 / z))` must lie in the hull of pixel centres `[0, W - 1] x [0, H - 1]`; its
bilinear taps are blended horizontally first. Without masks every covered view adds weight 1; with masks the
taps are alpha-weighted and the weight is the blended alpha.

Work order: the output rows are cut into bands of a few rows, the bands are shared among the cores (`prange`),
and for each band the loop runs over the images, then over tiles of the band's columns, then over its rows, so
that one image's source rows stay in cache while they are read and the band's accumulators stay in L2 across
all images. Before a tile is sampled, the bounding box of its footprint in the image is prefetched row after
row, a line at a time: the taps alone walk the image along slanted lines, which the hardware prefetcher does not
follow, and each miss would then stall the tap loads. Each row of a tile is done in three passes over small
buffers, so that the compiler vectorises the two that have no gathers: (1) coordinates, tap index, fractions
and coverage; (2) the four taps fetched (scalar loads, one per tap of a packed pixel); (3) the blend added into
the accumulators. A tile row whose pixels all land inside the image (`_row_inside`, tested at its two ends)
takes a pass (1) without the coverage tests and clamps, which cannot change its result there. What keeps the
passes vectorised (each checked in the generated code, BENCHMARKS.md has the times): inlined helpers
take and return scalars (one that wrote the buffers itself left pass (1) scalar), and packed bytes are
converted to float from int32 (`_byte`: numba widens integer arithmetic to int64, whose conversions took the
blend twice as long). Pure translations (`xla.is_shift`) take `_shift_kernel`, with the arithmetic of
`xla.accumulate_shift` and no per-pixel coordinates: each image's taps are contiguous runs of pixels.

The kernels read the images as they are stored (`source`), so that an integral allocates little beyond its
output: uint8 RGB as bytes (two horizontal taps in one unaligned 8-byte load, blended as the packed words of
`xla.pack_pixels`; the shift kernel packs each run of taps into a small buffer first), uint8 RGBA as its own
int32 words, any other type as values. The sums are bitwise those of packed words (the blend is the same).

numba is imported with this module, which `_integrate` imports only when the CPU path first runs; `cache=True`
keeps the compiled kernels on disk, so later processes load them instead of compiling.
"""

from __future__ import annotations

import sys
from typing import NamedTuple

import numba
import numpy as np
from llvmlite import ir
from numba import prange
from numba.core import cgutils, types
from numba.extending import intrinsic

from .._geometry.cameras import MIN_DEPTH
from .numba_target import use_wide_vectors

use_wide_vectors()  # before the first compilation: 512-bit vectors on AVX-512 CPUs

__all__ = ["Source", "source", "plane_sums", "shift_sums", "point_sums", "normalise"]

# Output rows per band and columns per tile: 16 rows of a 1080-wide RGB view hold 276 KB of accumulators,
# inside L2; a tile's footprint in one image is a few kB.
BAND = 16
TILE = 128
# Prefetch each tile's footprint before sampling it (see above): without, 1.5 x the time for 100 x 512^2.
TOUCH = True

# "contract" only (no other fast-math): multiply-adds fused like XLA's, so the coverage tests round alike;
# error_model "numpy": no ZeroDivisionError checks in the loops (divisions by zero are masked out).
_jit = numba.njit(parallel=True, cache=True, nogil=True, error_model="numpy", fastmath={"contract"})


@intrinsic
def _prefetch(typingctx, arr, index):
    """Ask for the cache line of `arr[index]` (a 1-d array) to be read into the cache (`llvm.prefetch`: read,
    highest locality); no load waits on it."""
    sig = types.void(arr, index)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return sig, codegen


def _load_at(bits: int, align: int):
    """The code generator of an intrinsic that loads the `bits`-bit integer at the address of `arr[index]` (a 1-d
    array), whatever the element type, assuming `align` bytes of alignment."""

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        return builder.load(builder.bitcast(ptr, ir.IntType(bits).as_pointer()), align=align)

    return codegen


@intrinsic
def _load_pair(typingctx, arr, index):
    """The words `arr[index]` and `arr[index + 1]` of a 1-d int32 array as one int64 (the first in the low half,
    little-endian), by one unaligned load: the two horizontal taps of a pixel in one load instead of two."""
    return types.int64(arr, index), _load_at(64, 4)


@intrinsic
def _load_bytes8(typingctx, arr, index):
    """The eight bytes `arr[index:index + 8]` of a 1-d uint8 array as one int64 (little-endian), by one unaligned
    load; the caller keeps `index + 8` within the array."""
    return types.int64(arr, index), _load_at(64, 1)


@intrinsic
def _load_bytes4(typingctx, arr, index):
    """The four bytes `arr[index:index + 4]` of a 1-d uint8 array as one int32 (little-endian), by one unaligned
    load; the caller keeps `index + 4` within the array."""
    return types.int32(arr, index), _load_at(32, 1)


@numba.njit(inline="always", error_model="numpy")
def _prefetch_box(img, m, ca, cb, ra, rb, width, height, step, per_line):
    """Prefetch one word per cache line of the bounding box of where the view pixels [ca, cb] x [ra, rb] land
    in the image, row after row, when all four corners lie in front (the box then holds the whole footprint).
    Prefetches rather than loads: nothing waits for them (a pass of loads, as before, took 5 % longer). `step`:
    elements of `img` per pixel, `per_line` pixels per 64-byte line (1, 16 for packed words; 3, 21 for RGB
    bytes)."""
    umin, umax, vmin, vmax = 1e30, -1e30, 1e30, -1e30
    for corner in range(4):
        uc = float(ca if corner % 2 == 0 else cb)
        vc = float(ra if corner < 2 else rb)
        z = m[2, 0] * uc + m[2, 1] * vc + m[2, 2]
        if not z > 1e-6:
            return
        u = (m[0, 0] * uc + m[0, 1] * vc + m[0, 2]) / z
        v = (m[1, 0] * uc + m[1, 1] * vc + m[1, 2]) / z
        umin, umax = min(umin, u), max(umax, u)
        vmin, vmax = min(vmin, v), max(vmax, v)
    x0 = max(int(np.floor(umin)), 0)
    x1 = min(int(np.floor(umax)) + 1, width - 1)
    y0 = max(int(np.floor(vmin)), 0)
    y1 = min(int(np.floor(vmax)) + 1, height - 1)
    for y in range(y0, y1 + 1):
        base = y * width
        for x in range(x0, x1 + per_line, per_line):
            _prefetch(img, (base + min(x, x1)) * step)


class Source(NamedTuple):
    """The images as the kernels read them (host arrays; the unused kind is a small dummy of the same rank, so
    that each kind of source compiles once).

    Attributes:
        words: (N, H * W) int32 packed pixels (`xla.pack_pixels`), or a (1, 1) dummy.
        values: (N, H * W, C) pixel values of any real type, or a (1, 1, 1) dummy.
        alpha: (N, H * W) float32 alpha in [0, 1], or a (1, 1) dummy.
        packed: whether `words` holds the pixels (else `rgb` when `raw`, else `values`).
        masked: whether `alpha` weights the taps.
        width, height: W, H of the images, in pixels (>= 2).
        rgb: (N, H * W * 3) uint8 RGB pixels as stored (no copy), or a (1, 8) dummy.
        raw: whether `rgb` holds the pixels.
    """

    words: np.ndarray
    values: np.ndarray
    alpha: np.ndarray
    packed: bool
    masked: bool
    width: int
    height: int
    rgb: np.ndarray
    raw: bool


# Each kernel allocates its scratch of one row of a tile per band, as separate (tile,) arrays (numba mishandles
# tuples of arrays made inside a prange body, and views of one 2-d buffer cost reference counts every row):
# `idx` top-left tap indices (uint32); `fu`, `fv` fractions, `ms` coverage, `g` value taps, `b` alpha taps
# (float32); `q` packed taps (int32). The inlined helpers take them as arguments.


# Helpers inlined into the kernels at numba's IR level, so they compile with the kernels' flags.
_inline = numba.njit(inline="always", error_model="numpy", fastmath={"contract"})


@_inline
def _taps(img, k, wu):
    """The four bilinear taps (top left, top right, bottom left, bottom right) of the pixel whose top-left tap is
    `img[k]` in a 1-d image of rows `wu` (uint64) long."""
    one = np.uint64(1)
    return img[k], img[k + one], img[k + wu], img[k + wu + one]


@_inline
def _byte(word, shift):
    """Byte `shift / 8` of a packed pixel word as float32. Converted from int32: numba's integer arithmetic
    widens to int64, and int64-to-float conversions took the blend loops twice as long (they vectorise to half
    as many lanes)."""
    return np.float32(np.int32((word >> shift) & 255))


@_inline
def _blend_bytes(x00, x01, x10, x11, shift, fu, fv):
    """The bilinear blend (horizontal first) of byte `shift / 8` of four packed tap words (`_byte`), at the
    fractions `fu`, `fv`: the arithmetic of `xla._taps`, term by term."""
    p00, p01, p10, p11 = _byte(x00, shift), _byte(x01, shift), _byte(x10, shift), _byte(x11, shift)
    top = p00 + fu * (p01 - p00)
    bottom = p10 + fu * (p11 - p10)
    return top + fv * (bottom - top)


@_inline
def _blend_masked(x00, x01, x10, x11, shift, b00, b01, b10, b11, fu, fv):
    """`_blend_bytes` of alpha-weighted taps (alpha `b..` per tap)."""
    p00 = _byte(x00, shift) * b00
    p01 = _byte(x01, shift) * b01
    p10 = _byte(x10, shift) * b10
    p11 = _byte(x11, shift) * b11
    top = p00 + fu * (p01 - p00)
    bottom = p10 + fu * (p11 - p10)
    return top + fv * (bottom - top)


@_inline
def _rgb_pair(img, k3, last):
    """Bytes `img[k3:k3 + 6]` (two neighbouring RGB pixels, `k3` = 3 x the left one's index) in bits 0-47 of an
    int64, by one 8-byte load at `k3`, or at `last` = len(img) - 8 and shifted down where the load would run past
    the image's end (its last pixel pair; branch-free)."""
    at = min(k3, last)
    return _load_bytes8(img, at) >> ((k3 - at) * np.int64(8))


@_inline
def _right_tap(low, high):
    """The right pixel of an RGB byte pair loaded as two int32 words (`low` bytes 0-3, `high` bytes 4-7): bytes
    3-5 in bits 0-23, by int32 shifts (int64 ones run at half the lanes)."""
    return ((low >> np.int32(24)) & np.int32(255)) | (high << np.int32(8))


@_inline
def _pack_run(img, k, m, out):
    """`out[:m]` = the RGB pixels k .. k + m - 1 of a 1-d byte image packed into words (`xla.pack_pixels`)."""
    base = np.int64(3 * k)
    groups = m // 4
    mask = np.int32(0xFFFFFF)
    for g in range(groups):
        o = base + np.int64(12 * g)
        a = _load_bytes4(img, o)
        b = _load_bytes4(img, o + np.int64(4))
        c = _load_bytes4(img, o + np.int64(8))
        out[4 * g] = a & mask
        out[4 * g + 1] = ((a >> np.int32(24)) & np.int32(0xFF)) | ((b & np.int32(0xFFFF)) << np.int32(8))
        out[4 * g + 2] = ((b >> np.int32(16)) & np.int32(0xFFFF)) | ((c & np.int32(0xFF)) << np.int32(16))
        out[4 * g + 3] = (c >> np.int32(8)) & mask
    for j in range(4 * groups, m):
        o = base + np.int64(3 * j)
        out[j] = np.int32(img[o]) | (np.int32(img[o + 1]) << np.int32(8)) | (np.int32(img[o + 2]) << np.int32(16))


@_inline
def _tap(u, v, inside, width, height):
    """Pass (1)'s end for one view pixel: (fraction u, fraction v, top-left tap index, coverage) of the image
    point (u, v) clamped into the hull of pixel centres when `inside`. Scalars in and out: the callers write the
    buffers (an inlined helper that wrote them itself kept LLVM from vectorising the loop: one scalar division
    per pixel)."""
    zero = np.float32(0.0)
    u = u if inside else zero
    v = v if inside else zero
    u0 = min(max(np.floor(u), zero), np.float32(width - 2))
    v0 = min(max(np.floor(v), zero), np.float32(height - 2))
    return (u - u0, v - v0, np.uint32(np.int32(v0) * np.int32(width) + np.int32(u0)),
            np.float32(1.0) if inside else zero)


@_inline
def _plane_coords(mt, r, c0, nc, hrow, width, height, idx, fus, fvs, ms):
    """Pass (1) of the plane kernel for view pixels (c0 .. c0 + nc - 1, r): `mt` the 12 entries of one image's
    (4, 3) plane map row by row; without branches (vectorised)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22, m30, m31, m32 = mt
    one, zero = np.float32(1.0), np.float32(0.0)
    umax, vmax = np.float32(width - 1), np.float32(height - 1)
    vf = np.float32(r)
    for col in range(nc):
        uf = np.float32(c0 + col)
        ok = hrow[col] & (((m32 + m30 * uf) + m31 * vf) > zero)
        rz = one / (((m22 + m20 * uf) + m21 * vf) if ok else one)
        u = ((m02 + m00 * uf) + m01 * vf) * rz
        v = ((m12 + m10 * uf) + m11 * vf) * rz
        inside = ok & (u >= zero) & (u <= umax) & (v >= zero) & (v <= vmax)
        fus[col], fvs[col], idx[col], ms[col] = _tap(u, v, inside, width, height)


@_inline
def _plane_coords_inside(mt, r, c0, nc, width, idx, fus, fvs):
    """Pass (1) for a tile row that lies wholly inside the image (`_row_inside`): the arithmetic of
    `_plane_coords` without the coverage tests and clamps, which cannot change its result there."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22, m30, m31, m32 = mt
    one = np.float32(1.0)
    vf = np.float32(r)
    for col in range(nc):
        uf = np.float32(c0 + col)
        rz = one / ((m22 + m20 * uf) + m21 * vf)
        u = ((m02 + m00 * uf) + m01 * vf) * rz
        v = ((m12 + m10 * uf) + m11 * vf) * rz
        u0 = np.floor(u)
        v0 = np.floor(v)
        fus[col] = u - u0
        fvs[col] = v - v0
        idx[col] = np.uint32(np.int32(v0) * np.int32(width) + np.int32(u0))


@_inline
def _row_inside(mt, r, ca, cb, width, height):
    """Whether every view pixel (ca .. cb, r) lands inside the image, in front of it, away from its last row and
    column by a margin: the map is projective along the row, so its image of the row is a segment, and the
    tests at both ends (with a margin far above float32 rounding) hold for every pixel between."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22, m30, m31, m32 = mt
    zero = np.float32(0.0)
    lo = np.float32(0.01)
    umax, vmax = np.float32(width - 1) - lo, np.float32(height - 1) - lo
    vf = np.float32(r)
    for uf in (np.float32(ca), np.float32(cb)):
        front = (m32 + m30 * uf) + m31 * vf
        z = (m22 + m20 * uf) + m21 * vf
        if not (front > zero and z > zero):
            return False
        u = ((m02 + m00 * uf) + m01 * vf) / z
        v = ((m12 + m10 * uf) + m11 * vf) / z
        if not (u >= lo and u <= umax and v >= lo and v <= vmax):
            return False
    return True

@_inline
def _point_coords(at, xs, ys, zs, hrow, nc, width, height, min_depth, idx, fus, fvs, ms):
    """Pass (1) of the point kernel: the view-frame points (xs, ys, zs) projected as `xla.point_maps` does,
    `at` the 12 entries of one image's (3, 4) point map row by row."""
    a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23 = at
    one, zero = np.float32(1.0), np.float32(0.0)
    umax, vmax = np.float32(width - 1), np.float32(height - 1)
    for col in range(nc):
        px, py, pz = xs[col], ys[col], zs[col]
        z = ((a23 + a20 * px) + a21 * py) + a22 * pz
        ok = hrow[col] & (z > min_depth)
        rz = one / (z if ok else one)
        u = (((a03 + a00 * px) + a01 * py) + a02 * pz) * rz
        v = (((a13 + a10 * px) + a11 * py) + a12 * pz) * rz
        inside = ok & (u >= zero) & (u <= umax) & (v >= zero) & (v <= vmax)
        fus[col], fvs[col], idx[col], ms[col] = _tap(u, v, inside, width, height)


@_inline
def _blend_pairs(top_pairs, bottom_pairs, r, c0, nc, fus, fvs, ms, acc):
    """Pass (3) of RGB pixels whose taps are pairs of packed words (the top pair of view pixel `col` in
    `top_pairs[2 col], top_pairs[2 col + 1]`, the bottom one likewise): unpack, blend and accumulate the three
    channels in one pass (vectorised)."""
    a0 = acc[0, r, c0:c0 + nc]
    a1 = acc[1, r, c0:c0 + nc]
    a2 = acc[2, r, c0:c0 + nc]
    for col in range(nc):
        fu, fv, m = fus[col], fvs[col], ms[col]
        x00, x01 = top_pairs[2 * col], top_pairs[2 * col + 1]
        x10, x11 = bottom_pairs[2 * col], bottom_pairs[2 * col + 1]
        a0[col] += _blend_bytes(x00, x01, x10, x11, 0, fu, fv) * m
        a1[col] += _blend_bytes(x00, x01, x10, x11, 8, fu, fv) * m
        a2[col] += _blend_bytes(x00, x01, x10, x11, 16, fu, fv) * m


@_inline
def _blend_row(src, i, r, c0, nc, idx, fus, fvs, ms, q00, q01, q10, q11, g00, g01, g10, g11, b00, b01, b10, b11,
               t0, t1, acc):
    """Passes (2) and (3) for view pixels (c0 .. c0 + nc - 1, r) of image i, after pass (1) filled `idx`, `fus`,
    `fvs` and `ms`: the weight (1 per covered view, or the blended alpha) and the taps, blended horizontally
    first, added into `acc` (C + 1, Hv, Wv); the other buffers are scratch for the taps (`q` packed, `g` values,
    `b` alpha, `t` the top and bottom pairs of packed RGB taps). The inner loops of the kernels, one straight
    loop per pass and kind of pixel so that the compiler vectorises each; hence its length."""
    channels = acc.shape[0] - 1
    wu = np.uint64(src.width)
    aw = acc[channels, r, c0:c0 + nc]
    if src.masked:
        a_i = src.alpha[i]
        for col in range(nc):
            b00[col], b01[col], b10[col], b11[col] = _taps(a_i, np.uint64(idx[col]), wu)
        for col in range(nc):
            fu = fus[col]
            top = b00[col] + fu * (b01[col] - b00[col])
            bottom = b10[col] + fu * (b11[col] - b10[col])
            aw[col] += (top + fvs[col] * (bottom - top)) * ms[col]
    else:
        for col in range(nc):
            aw[col] += ms[col]
    if src.raw:
        # (2) RGB bytes as stored: each row's two taps (six bytes) in one unaligned 8-byte load.
        # A load runs at most two bytes past the image's end (its last pixel pair), into the next image: only
        # the last image's loads are kept inside it (`last`), which costs that loop a third more time.
        img = src.rgb[i]
        w3 = np.int64(3 * src.width)
        if i < src.rgb.shape[0] - 1:
            for col in range(nc):
                k3 = np.int64(idx[col]) * np.int64(3)
                t0[col] = _load_bytes8(img, k3)
                t1[col] = _load_bytes8(img, k3 + w3)
        else:
            last = np.int64(img.shape[0] - 8)
            for col in range(nc):
                k3 = np.int64(idx[col]) * np.int64(3)
                t0[col] = _rgb_pair(img, k3, last)
                t1[col] = _rgb_pair(img, k3 + w3, last)
        # (3) as for packed pairs: the left tap is the low int32 word (bytes 0-3, the blend reads 0-2), the right
        # one bytes 3-5 (`_right_tap`).
        h0, h1 = t0.view(np.int32), t1.view(np.int32)
        a0 = acc[0, r, c0:c0 + nc]
        a1 = acc[1, r, c0:c0 + nc]
        a2 = acc[2, r, c0:c0 + nc]
        if src.masked:
            for col in range(nc):
                fu, fv, m = fus[col], fvs[col], ms[col]
                x00, x10 = h0[2 * col], h1[2 * col]
                x01, x11 = _right_tap(x00, h0[2 * col + 1]), _right_tap(x10, h1[2 * col + 1])
                w00, w01, w10, w11 = b00[col], b01[col], b10[col], b11[col]
                a0[col] += _blend_masked(x00, x01, x10, x11, 0, w00, w01, w10, w11, fu, fv) * m
                a1[col] += _blend_masked(x00, x01, x10, x11, 8, w00, w01, w10, w11, fu, fv) * m
                a2[col] += _blend_masked(x00, x01, x10, x11, 16, w00, w01, w10, w11, fu, fv) * m
        else:
            for col in range(nc):
                fu, fv, m = fus[col], fvs[col], ms[col]
                x00, x10 = h0[2 * col], h1[2 * col]
                x01, x11 = _right_tap(x00, h0[2 * col + 1]), _right_tap(x10, h1[2 * col + 1])
                a0[col] += _blend_bytes(x00, x01, x10, x11, 0, fu, fv) * m
                a1[col] += _blend_bytes(x00, x01, x10, x11, 8, fu, fv) * m
                a2[col] += _blend_bytes(x00, x01, x10, x11, 16, fu, fv) * m
        return
    if src.packed:
        # (2) one load per tap fetches every channel of a packed pixel.
        img = src.words[i]
        if channels == 3 and not src.masked:
            # (2) RGB: each row's two taps in one load (`_load_pair`), kept as pairs of int32 words.
            w64 = np.int64(src.width)
            for col in range(nc):
                k = np.int64(idx[col])
                t0[col] = _load_pair(img, k)
                t1[col] = _load_pair(img, k + w64)
            _blend_pairs(t0.view(np.int32), t1.view(np.int32), r, c0, nc, fus, fvs, ms, acc)
            return
        for col in range(nc):
            q00[col], q01[col], q10[col], q11[col] = _taps(img, np.uint64(idx[col]), wu)
        # (3) any channel count: per channel, unpack, blend and accumulate (vectorised).
        for c in range(channels):
            sh = np.int32(8 * c)
            a = acc[c, r, c0:c0 + nc]
            if src.masked:
                for col in range(nc):
                    a[col] += _blend_masked(q00[col], q01[col], q10[col], q11[col], sh, b00[col], b01[col],
                                            b10[col], b11[col], fus[col], fvs[col]) * ms[col]
            else:
                for col in range(nc):
                    a[col] += _blend_bytes(q00[col], q01[col], q10[col], q11[col], sh, fus[col], fvs[col]) * ms[col]
        return
    for c in range(channels):
        # (2) the taps of one channel; (3) blend and accumulate.
        img_c = src.values[i, :, c]
        for col in range(nc):
            g00[col], g01[col], g10[col], g11[col] = _taps(img_c, np.uint64(idx[col]), wu)  # as float32
        a = acc[c, r, c0:c0 + nc]
        if src.masked:
            for col in range(nc):
                fu = fus[col]
                p00, p01 = g00[col] * b00[col], g01[col] * b01[col]
                p10, p11 = g10[col] * b10[col], g11[col] * b11[col]
                top = p00 + fu * (p01 - p00)
                bottom = p10 + fu * (p11 - p10)
                a[col] += (top + fvs[col] * (bottom - top)) * ms[col]
        else:
            for col in range(nc):
                fu = fus[col]
                top = g00[col] + fu * (g01[col] - g00[col])
                bottom = g10[col] + fu * (g11[col] - g10[col])
                a[col] += (top + fvs[col] * (bottom - top)) * ms[col]


@_jit
def _plane_kernel(src, maps, hit, band, tile, acc):
    """Sums into `acc` (C + 1, Hv, Wv) of the images of `src` sampled through (N, 4, 3) float32 plane maps where
    `hit` (Hv, Wv) holds. A numba kernel (the module docstring gives its work order): the XLA plane path runs
    does the same gathers with neither this cache-aware order nor vectorised passes, so this stays compiled
    code over host arrays."""
    n = maps.shape[0]
    hv, wv = hit.shape
    bands = (hv + band - 1) // band
    for b in prange(bands):
        r0 = b * band
        r1 = min(hv, r0 + band)
        idx = np.empty(tile, np.uint32)
        fus = np.empty(tile, np.float32)
        fvs = np.empty(tile, np.float32)
        ms = np.empty(tile, np.float32)
        q00 = np.empty(tile, np.int32)
        q01 = np.empty(tile, np.int32)
        q10 = np.empty(tile, np.int32)
        q11 = np.empty(tile, np.int32)
        g00 = np.empty(tile, np.float32)
        g01 = np.empty(tile, np.float32)
        g10 = np.empty(tile, np.float32)
        g11 = np.empty(tile, np.float32)
        b00 = np.empty(tile, np.float32)
        b01 = np.empty(tile, np.float32)
        b10 = np.empty(tile, np.float32)
        b11 = np.empty(tile, np.float32)
        t0 = np.empty(tile, np.int64)
        t1 = np.empty(tile, np.int64)
        n_tiles = (wv + tile - 1) // tile
        full = np.empty((r1 - r0, n_tiles), np.bool_)  # rows of a tile that the view's rays all hit
        for r in range(r0, r1):
            for t in range(n_tiles):
                full[r - r0, t] = np.all(hit[r, t * tile:min(wv, (t + 1) * tile)])
        for i in range(n):
            m = maps[i]
            mt = (m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1], m[2, 2], m[3, 0], m[3, 1],
                  m[3, 2])
            for c0 in range(0, wv, tile):
                nc = min(wv, c0 + tile) - c0
                if src.packed and TOUCH:
                    _prefetch_box(src.words[i], m, c0, c0 + nc - 1, r0, r1 - 1, src.width, src.height, 1, 16)
                elif src.raw and TOUCH:
                    _prefetch_box(src.rgb[i], m, c0, c0 + nc - 1, r0, r1 - 1, src.width, src.height, 3, 21)
                for r in range(r0, r1):
                    if full[r - r0, c0 // tile] and _row_inside(mt, r, c0, c0 + nc - 1, src.width, src.height):
                        _plane_coords_inside(mt, r, c0, nc, src.width, idx, fus, fvs)
                        ms[:nc] = np.float32(1.0)
                    else:
                        _plane_coords(mt, r, c0, nc, hit[r, c0:c0 + nc], src.width, src.height, idx, fus, fvs, ms)
                    _blend_row(src, i, r, c0, nc, idx, fus, fvs, ms, q00, q01, q10, q11, g00, g01, g10, g11,
                               b00, b01, b10, b11, t0, t1, acc)


@_jit
def _point_kernel(src, maps, pts, hit, min_depth, band, tile, acc):
    """`_plane_kernel` for any surface: (N, 3, 4) float32 point maps applied to the view-frame points `pts`
    (3, Hv, Wv) float32 where `hit` holds, in front of an image when z > `min_depth`. A numba kernel for the
    same reason as `_plane_kernel`."""
    n = maps.shape[0]
    hv, wv = hit.shape
    bands = (hv + band - 1) // band
    for b in prange(bands):
        r0 = b * band
        r1 = min(hv, r0 + band)
        idx = np.empty(tile, np.uint32)
        fus = np.empty(tile, np.float32)
        fvs = np.empty(tile, np.float32)
        ms = np.empty(tile, np.float32)
        q00 = np.empty(tile, np.int32)
        q01 = np.empty(tile, np.int32)
        q10 = np.empty(tile, np.int32)
        q11 = np.empty(tile, np.int32)
        g00 = np.empty(tile, np.float32)
        g01 = np.empty(tile, np.float32)
        g10 = np.empty(tile, np.float32)
        g11 = np.empty(tile, np.float32)
        b00 = np.empty(tile, np.float32)
        b01 = np.empty(tile, np.float32)
        b10 = np.empty(tile, np.float32)
        b11 = np.empty(tile, np.float32)
        t0 = np.empty(tile, np.int64)
        t1 = np.empty(tile, np.int64)
        for i in range(n):
            a = maps[i]
            at = (a[0, 0], a[0, 1], a[0, 2], a[0, 3], a[1, 0], a[1, 1], a[1, 2], a[1, 3], a[2, 0], a[2, 1], a[2, 2],
                  a[2, 3])
            for c0 in range(0, wv, tile):
                nc = min(wv, c0 + tile) - c0
                for r in range(r0, r1):
                    _point_coords(at, pts[0, r, c0:c0 + nc], pts[1, r, c0:c0 + nc], pts[2, r, c0:c0 + nc],
                                  hit[r, c0:c0 + nc], nc, src.width, src.height, min_depth, idx, fus, fvs, ms)
                    _blend_row(src, i, r, c0, nc, idx, fus, fvs, ms, q00, q01, q10, q11, g00, g01, g10, g11,
                               b00, b01, b10, b11, t0, t1, acc)


@_jit
def _shift_kernel(src, maps, band, acc):
    """`_plane_kernel` for maps that are pure translations (`xla.is_shift`), with the arithmetic of
    `xla.accumulate_shift`: image i is sampled at (u + tx_i, v + ty_i), so its taps are contiguous runs of
    pixels at one sub-pixel offset (no gathers, no per-pixel coordinates; vectorised). One kernel, not helpers
    per channel kind, so that each run of taps is sliced once and its loops stay in the compiler's view: hence
    its length."""
    words, values, alpha, packed, masked, width, height, rgb, raw = src
    n = maps.shape[0]
    channels = acc.shape[0] - 1
    hv, wv = acc.shape[1], acc.shape[2]
    zero = np.float32(0.0)
    bands = (hv + band - 1) // band
    for b in prange(bands):
        r0 = b * band
        r1 = min(hv, r0 + band)
        # RGB bytes (`raw`): a run's two rows of taps packed into words here first (`_pack_run`).
        s0 = np.empty(wv + 1, np.int32)
        s1 = np.empty(wv + 1, np.int32)
        for i in range(n):
            tx = maps[i, 0, 2] / maps[i, 2, 2]
            ty = maps[i, 1, 2] / maps[i, 2, 2]
            fx, fy = np.floor(tx), np.floor(ty)
            fu, fv = tx - fx, ty - fy
            if not (fx > -wv and fx < width and fy > -hv and fy < height):
                continue
            ox, oy = int(fx), int(fy)
            # Samples x + fu in [0, W - 1]: x <= W - 2, or W - 1 when fu == 0 (its right tap then has weight 0
            # and is read at x itself); likewise for rows.
            dx = 0 if fu == zero else 1
            dy = 0 if fv == zero else width
            lo = max(0, -ox)
            hi = min(wv, width - 1 - ox + (1 - dx))
            if hi <= lo:
                continue
            packed_below = -1  # RGB bytes: the image row whose run `s1` holds (the next view row's top row)
            for r in range(r0, r1):
                y = r + oy
                if y < 0 or y > height - 1 or (y == height - 1 and dy != 0):
                    continue
                # The four taps of the run as slices (loop indices the compiler knows are in bounds).
                k = y * width + ox + lo
                m = hi - lo
                aw = acc[channels, r, lo:hi]
                if masked:
                    a00, a01 = alpha[i, k:k + m], alpha[i, k + dx:k + dx + m]
                    a10, a11 = alpha[i, k + dy:k + dy + m], alpha[i, k + dy + dx:k + dy + dx + m]
                    for j in range(m):
                        top = a00[j] + fu * (a01[j] - a00[j])
                        bottom = a10[j] + fu * (a11[j] - a10[j])
                        aw[j] += top + fv * (bottom - top)
                else:
                    for j in range(m):
                        aw[j] += np.float32(1.0)
                if raw or (packed and channels == 3 and not masked):
                    # RGB: the three channels in one pass, from packed words or from RGB bytes whose run of top
                    # and bottom taps is packed into words first (the top row reused from the view row above,
                    # whose bottom row it was).
                    if raw:
                        if packed_below == y and dy != 0:
                            s0, s1 = s1, s0
                        else:
                            _pack_run(rgb[i], k, m + dx, s0)
                        _pack_run(rgb[i], k + dy, m + dx, s1)
                        packed_below = y + 1
                        q00, q01, q10, q11 = s0[:m], s0[dx:dx + m], s1[:m], s1[dx:dx + m]
                    else:
                        q00, q01 = words[i, k:k + m], words[i, k + dx:k + dx + m]
                        q10, q11 = words[i, k + dy:k + dy + m], words[i, k + dy + dx:k + dy + dx + m]
                    a0, a1, a2 = acc[0, r, lo:hi], acc[1, r, lo:hi], acc[2, r, lo:hi]
                    if masked:
                        for j in range(m):
                            x00, x01, x10, x11 = q00[j], q01[j], q10[j], q11[j]
                            w00, w01, w10, w11 = a00[j], a01[j], a10[j], a11[j]
                            a0[j] += _blend_masked(x00, x01, x10, x11, 0, w00, w01, w10, w11, fu, fv)
                            a1[j] += _blend_masked(x00, x01, x10, x11, 8, w00, w01, w10, w11, fu, fv)
                            a2[j] += _blend_masked(x00, x01, x10, x11, 16, w00, w01, w10, w11, fu, fv)
                    else:
                        for j in range(m):
                            x00, x01, x10, x11 = q00[j], q01[j], q10[j], q11[j]
                            a0[j] += _blend_bytes(x00, x01, x10, x11, 0, fu, fv)
                            a1[j] += _blend_bytes(x00, x01, x10, x11, 8, fu, fv)
                            a2[j] += _blend_bytes(x00, x01, x10, x11, 16, fu, fv)
                    continue
                for c in range(channels):
                    a = acc[c, r, lo:hi]
                    if packed:
                        q00, q01 = words[i, k:k + m], words[i, k + dx:k + dx + m]
                        q10, q11 = words[i, k + dy:k + dy + m], words[i, k + dy + dx:k + dy + dx + m]
                        sh = np.int32(8 * c)
                        if masked:
                            for j in range(m):
                                a[j] += _blend_masked(q00[j], q01[j], q10[j], q11[j], sh, a00[j], a01[j], a10[j],
                                                      a11[j], fu, fv)
                        else:
                            for j in range(m):
                                a[j] += _blend_bytes(q00[j], q01[j], q10[j], q11[j], sh, fu, fv)
                    else:
                        g00, g01 = values[i, k:k + m, c], values[i, k + dx:k + dx + m, c]
                        g10, g11 = values[i, k + dy:k + dy + m, c], values[i, k + dy + dx:k + dy + dx + m, c]
                        if masked:
                            for j in range(m):
                                p00, p01 = np.float32(g00[j]) * a00[j], np.float32(g01[j]) * a01[j]
                                p10, p11 = np.float32(g10[j]) * a10[j], np.float32(g11[j]) * a11[j]
                                top = p00 + fu * (p01 - p00)
                                bottom = p10 + fu * (p11 - p10)
                                a[j] += top + fv * (bottom - top)
                        else:
                            for j in range(m):
                                p00, p01 = np.float32(g00[j]), np.float32(g01[j])
                                p10, p11 = np.float32(g10[j]), np.float32(g11[j])
                                top = p00 + fu * (p01 - p00)
                                bottom = p10 + fu * (p11 - p10)
                                a[j] += top + fv * (bottom - top)


@_jit
def _normalise(acc, image, weight):
    channels = acc.shape[0] - 1
    hv, wv = weight.shape
    zero = np.float32(0.0)
    for r in prange(hv):
        for col in range(wv):
            wsum = acc[channels, r, col]
            covered = wsum > np.float32(1e-6)
            weight[r, col] = wsum if covered else zero
            for c in range(channels):
                image[r, col, c] = acc[c, r, col] / wsum if covered else zero


def source(images: np.ndarray, alpha: np.ndarray | None) -> Source:
    """The images as the kernels read them, without copying the pixels where their layout allows.

    uint8 RGB is read as stored (`raw`), uint8 RGBA as one little-endian int32 word per pixel (the packing of
    `xla.pack_pixels`), anything else as values of its own type (grey uint8 too: packed into words it took four
    times the memory and was no faster). Only images that are not C-contiguous are copied.

    Args:
        images: (N, H, W, C) host pixels of any real type, H, W >= 2.
        alpha: (N, H * W) alpha in [0, 1], or None.
    """
    n, h, w, c = images.shape
    x = np.ascontiguousarray(images)
    a = np.zeros((1, 1), np.float32) if alpha is None else np.asarray(alpha, np.float32)
    # The unused kinds are dummies of the same rank, so that each kind of source compiles once.
    no_words, no_values = np.zeros((1, 1), np.int32), np.zeros((1, 1, 1), np.float32)
    no_rgb = np.zeros((1, 8), np.uint8)
    common = dict(alpha=a, masked=alpha is not None, width=int(w), height=int(h))
    little = sys.byteorder == "little"  # the byte loads and word views assume it
    if x.dtype == np.uint8 and c == 3 and little:
        return Source(no_words, no_values, packed=False, rgb=x.reshape(n, h * w * 3), raw=True, **common)
    if x.dtype == np.uint8 and c == 4 and little:
        return Source(x.reshape(n, h * w * 4).view(np.int32), no_values, packed=True, rgb=no_rgb, raw=False, **common)
    return Source(no_words, x.reshape(n, h * w, c), packed=False, rgb=no_rgb, raw=False, **common)


def readonly(a: np.ndarray) -> np.ndarray:
    """`a` as a read-only view (no copy). The kernels only read their inputs, and numba compiles a kernel once
    per writable and once per read-only array argument (`np.asarray` of a JAX array is read-only, a host array
    is not): passing every input read-only gives each kind of source one compilation, whoever made the arrays."""
    if not a.flags.writeable:
        return a
    view = a.view()
    view.flags.writeable = False
    return view


def _readonly_source(src: Source) -> Source:
    return src._replace(words=readonly(src.words), values=readonly(src.values), alpha=readonly(src.alpha),
                        rgb=readonly(src.rgb))


def plane_sums(src: Source, channels: int, maps: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """(C + 1, Hv, Wv) float32: the C sums of (alpha-weighted) bilinear samples of `src` (C `channels`), then
    the weight sum, through `maps` (N, 4, 3) float32 plane maps (`xla.plane_maps`) where `hit` (Hv, Wv) bool
    (the view rays that meet the plane in front of the view) holds."""
    acc = np.zeros((channels + 1,) + np.shape(hit), np.float32)
    _plane_kernel(_readonly_source(src), readonly(np.asarray(maps, np.float32)), readonly(np.asarray(hit, np.bool_)),
                  BAND, TILE, acc)
    return acc


def shift_sums(src: Source, channels: int, maps: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """`plane_sums` for maps that are pure translations (`xla.is_shift`), by the gather-free kernel."""
    acc = np.zeros((channels + 1,) + np.shape(hit), np.float32)
    _shift_kernel(_readonly_source(src), readonly(np.asarray(maps, np.float32)), BAND, acc)
    hit = np.asarray(hit, np.bool_)
    if not hit.all():
        acc *= hit
    return acc


def point_sums(src: Source, channels: int, maps: np.ndarray, points: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """`plane_sums` for any surface: `maps` (N, 3, 4) float32 point maps (`xla.point_maps`) applied to the
    view-frame surface points `points` (Hv, Wv, 3) float32 of the view pixels where `hit` is true."""
    pts = np.ascontiguousarray(np.moveaxis(np.asarray(points, np.float32), -1, 0))
    acc = np.zeros((channels + 1,) + np.shape(hit), np.float32)
    _point_kernel(_readonly_source(src), readonly(np.asarray(maps, np.float32)), readonly(pts),
                  readonly(np.asarray(hit, np.bool_)), np.float32(MIN_DEPTH), BAND, TILE, acc)
    return acc


def normalise(acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(image (Hv, Wv, C), weight (Hv, Wv)) from `plane_sums`, as `api._normalise` makes them."""
    image = np.empty(acc.shape[1:] + (acc.shape[0] - 1,), np.float32)
    weight = np.empty(acc.shape[1:], np.float32)
    _normalise(acc, image, weight)
    return image, weight
