"""The Triton source of the planar integral's GPU kernel (`triton_kernel`: when it runs and how it is called).
Imported only where triton is installed (`triton_kernel.kernel`): `import peeropt` never needs it.

`plane_sums_kernel(src, maps, hit, n, width, height, view_width, view_height, k_layers, out, CHANNELS, TH, TW,
SHIFT, BITCAST, TILE_TEST)`: `src` (N * H * W,) int32 packed pixels (channel c in bits 8c .. 8c + 7), `maps`
(K * N * 12,) float32 plane maps (`xla.plane_maps`: rows x, y, z, front), `hit` (K * Hv * Wv,) int32, `out`
(CHANNELS + 1, K, Hv, Wv) float32 (the channel sums, then the weight sum), on a grid (K, cdiv(Hv, TH),
cdiv(Wv, TW)). `BITCAST`: bytes to floats by their bits (`_channel`), the same sums. `TILE_TEST` (shift form):
one inside test per tile and image, the per-pixel tests only where the tile is not wholly inside (`_sample`),
the same sums.
"""

import triton
import triton.language as tl

__all__ = ["SIGNATURE", "plane_sums_kernel"]

# `plane_sums_kernel`'s argument types as Triton's ahead-of-time compiler takes them (`triton.compiler.ASTSource`:
# the tests and benchmarks/sass_triton.py build it for sm_90 without a GPU); the constexprs are given with it.
SIGNATURE = {"src_ptr": "*i32", "maps_ptr": "*fp32", "hit_ptr": "*i32", "n": "i32", "width": "i32", "height": "i32",
             "view_width": "i32", "view_height": "i32", "k_layers": "i32", "out_ptr": "*fp32", "CHANNELS": "constexpr",
             "TH": "constexpr", "TW": "constexpr", "SHIFT": "constexpr", "BITCAST": "constexpr",
             "TILE_TEST": "constexpr"}


@triton.jit
def _channel(t00, t01, t10, t11, fu, fv, BITS: tl.constexpr, BITCAST: tl.constexpr):
    # One channel (bits BITS .. BITS + 7 of the packed words) of the four taps, blended bilinearly. BITCAST: the
    # bytes become floats without a conversion instruction (a GPU's conversions run at a fraction of its float
    # rate): the word 0x4B0000XX is the float 2^23 + XX, so a tap is that minus 2^23 and a difference of two taps
    # is the difference of the two floats, both exact: the same values, the same blend, bit for bit.
    if BITCAST:
        a2 = (((t00 >> BITS) & 255) | 0x4B000000).to(tl.float32, bitcast=True)
        b2 = (((t01 >> BITS) & 255) | 0x4B000000).to(tl.float32, bitcast=True)
        c2 = (((t10 >> BITS) & 255) | 0x4B000000).to(tl.float32, bitcast=True)
        d2 = (((t11 >> BITS) & 255) | 0x4B000000).to(tl.float32, bitcast=True)
        top = (a2 - 8388608.0) + fu * (b2 - a2)
        bottom = (c2 - 8388608.0) + fu * (d2 - c2)
    else:
        a = ((t00 >> BITS) & 255).to(tl.float32)
        b = ((t01 >> BITS) & 255).to(tl.float32)
        c = ((t10 >> BITS) & 255).to(tl.float32)
        d = ((t11 >> BITS) & 255).to(tl.float32)
        top = a + fu * (b - a)
        bottom = c + fu * (d - c)
    return top + fv * (bottom - top)


@triton.jit
def _blend(src_ptr, i00, o01, o10, o11, fu, fv, mf, acc0, acc1, acc2, acc3, CHANNELS: tl.constexpr,
           BITCAST: tl.constexpr):
    # Four taps of packed uint8 pixels (channel c in bits 8c .. 8c + 7), blended per channel.
    t00 = tl.load(src_ptr + i00)
    t01 = tl.load(src_ptr + i00 + o01)
    t10 = tl.load(src_ptr + i00 + o10)
    t11 = tl.load(src_ptr + i00 + o11)
    acc0 += _channel(t00, t01, t10, t11, fu, fv, 0, BITCAST) * mf
    if CHANNELS > 1:
        acc1 += _channel(t00, t01, t10, t11, fu, fv, 8, BITCAST) * mf
    if CHANNELS > 2:
        acc2 += _channel(t00, t01, t10, t11, fu, fv, 16, BITCAST) * mf
    if CHANNELS > 3:
        acc3 += _channel(t00, t01, t10, t11, fu, fv, 24, BITCAST) * mf
    return acc0, acc1, acc2, acc3


@triton.jit
def _sample(src_ptr, maps_ptr, i, use, seen, uo, vo, cc, rc, width, height, view_width, view_height, tile_box,
            acc0, acc1, acc2, acc3, accw, CHANNELS: tl.constexpr, SHIFT: tl.constexpr, BITCAST: tl.constexpr,
            TILE_TEST: tl.constexpr):
    # One image's samples at the tile's pixels (`use`: the image is a real one, not the unrolled spare;
    # `tile_box`: the tile's first and last view column and row, its pixels' word offsets and whether the view
    # sees all of them, for the shift form's whole-tile test).
    c_lo, c_hi, r_lo, r_hi, pix, all_seen = tile_box
    m = maps_ptr + i * 12
    if SHIFT:
        # `xla.accumulate_shift`: one integer offset and one pair of fractions for the whole image.
        m8 = tl.load(m + 8)
        tx = tl.load(m + 2) / m8
        ty = tl.load(m + 5) / m8
        fx = tl.floor(tx)
        fy = tl.floor(ty)
        fu = tx - fx
        fv = ty - fy
        ix = tl.minimum(tl.maximum(fx, -view_width - 1.0), width + 1.0).to(tl.int32)
        iy = tl.minimum(tl.maximum(fy, -view_height - 1.0), height + 1.0).to(tl.int32)
        right = (fu > 0).to(tl.int32)
        down = (fv > 0).to(tl.int32)
        o01 = right
        o10 = down * width
        full = False
        if TILE_TEST:
            # The whole tile inside the image (and seen): no pixel needs a test, and its taps' words are the
            # tile's own offsets (`pix`, the same in every image) plus one number per image.
            full = (all_seen & use & (c_lo + ix >= 0) & (c_hi + ix <= width - 1 - right) & (r_lo + iy >= 0)
                    & (r_hi + iy <= height - 1 - down))
        if full:
            i00 = pix + (i * (width * height) + iy * width + ix)
            mf = tl.full(pix.shape, 1.0, tl.float32)
        else:
            x = cc + ix
            y = rc + iy
            inside = seen & use & (x >= 0) & (x <= width - 1 - right) & (y >= 0) & (y <= height - 1 - down)
            i00 = tl.where(inside, i * (width * height) + y * width + x, 0)
            mf = inside.to(tl.float32)
    else:
        x = tl.load(m) * uo + tl.load(m + 1) * vo + tl.load(m + 2)
        y = tl.load(m + 3) * uo + tl.load(m + 4) * vo + tl.load(m + 5)
        ok = seen & use & (tl.load(m + 9) * uo + tl.load(m + 10) * vo + tl.load(m + 11) > 0)
        z = tl.load(m + 6) * uo + tl.load(m + 7) * vo + tl.load(m + 8)
        rz = 1.0 / tl.where(ok, z, 1.0)
        u = x * rz
        v = y * rz
        inside = ok & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        u = tl.where(inside, u, 0.0)
        v = tl.where(inside, v, 0.0)
        u0 = tl.minimum(tl.maximum(tl.floor(u), 0.0), width - 2.0)
        v0 = tl.minimum(tl.maximum(tl.floor(v), 0.0), height - 2.0)
        fu = u - u0
        fv = v - v0
        i00 = i * (width * height) + v0.to(tl.int32) * width + u0.to(tl.int32)
        o01 = 1
        o10 = width
        mf = inside.to(tl.float32)
    acc0, acc1, acc2, acc3 = _blend(src_ptr, i00, o01, o10, o01 + o10, fu, fv, mf, acc0, acc1, acc2, acc3,
                                   CHANNELS, BITCAST)
    return acc0, acc1, acc2, acc3, accw + mf


@triton.jit
def plane_sums_kernel(src_ptr, maps_ptr, hit_ptr, n, width, height, view_width, view_height, k_layers, out_ptr,
                      CHANNELS: tl.constexpr, TH: tl.constexpr, TW: tl.constexpr, SHIFT: tl.constexpr,
                      BITCAST: tl.constexpr = False, TILE_TEST: tl.constexpr = False):
    # One program: a TH x TW tile of one layer's output pixels, every image in turn, two per step.
    layer = tl.program_id(0)
    rows = tl.program_id(1) * TH + tl.arange(0, TH)[:, None]
    cols = tl.program_id(2) * TW + tl.arange(0, TW)[None, :]
    live = (rows < view_height) & (cols < view_width)
    rc = tl.minimum(rows, view_height - 1) + tl.zeros((TH, TW), tl.int32)
    cc = tl.minimum(cols, view_width - 1) + tl.zeros((TH, TW), tl.int32)
    npix = view_width * view_height
    pc = rc * view_width + cc
    seen = tl.load(hit_ptr + layer * npix + pc) > 0
    uo = cc.to(tl.float32)
    vo = rc.to(tl.float32)
    maps = maps_ptr + layer * (n * 12)
    c_lo = tl.minimum(tl.program_id(2) * TW, view_width - 1)
    r_lo = tl.minimum(tl.program_id(1) * TH, view_height - 1)
    tile_box = (c_lo, tl.minimum(c_lo + TW - 1, view_width - 1), r_lo, tl.minimum(r_lo + TH - 1, view_height - 1),
                rc * width + cc, tl.min(seen.to(tl.int32)) > 0)
    acc0 = tl.zeros((TH, TW), tl.float32)
    acc1 = tl.zeros((TH, TW), tl.float32)
    acc2 = tl.zeros((TH, TW), tl.float32)
    acc3 = tl.zeros((TH, TW), tl.float32)
    accw = tl.zeros((TH, TW), tl.float32)
    for j in range(0, tl.cdiv(n, 2)):
        i = 2 * j
        acc0, acc1, acc2, acc3, accw = _sample(src_ptr, maps, i, i < n, seen, uo, vo, cc, rc, width, height,
                                              view_width, view_height, tile_box, acc0, acc1, acc2, acc3, accw,
                                              CHANNELS, SHIFT, BITCAST, TILE_TEST)
        k = tl.minimum(i + 1, n - 1)
        acc0, acc1, acc2, acc3, accw = _sample(src_ptr, maps, k, i + 1 < n, seen, uo, vo, cc, rc, width, height,
                                              view_width, view_height, tile_box, acc0, acc1, acc2, acc3, accw,
                                              CHANNELS, SHIFT, BITCAST, TILE_TEST)
    plane = k_layers * npix  # the output is (CHANNELS + 1, layers, Hv, Wv): channel planes, then the weight
    out = out_ptr + layer * npix + pc
    tl.store(out, acc0, mask=live)
    if CHANNELS > 1:
        tl.store(out + plane, acc1, mask=live)
    if CHANNELS > 2:
        tl.store(out + 2 * plane, acc2, mask=live)
    if CHANNELS > 3:
        tl.store(out + 3 * plane, acc3, mask=live)
    tl.store(out + CHANNELS * plane, accw, mask=live)
