"""The planar integral's GPU kernel written in Triton itself and called through jax-triton: the supported path
once JAX drops its Pallas Triton backend (deprecated since JAX 0.11; `pallas.py` is the Pallas form).

Same arithmetic as `pallas.plane_sums` in its default configuration (2D tiles of output pixels, two images per
loop step, clamped taps, float blend), in both forms: the general one (each pixel's own homography, divide,
weights and four gathered taps) and, for maps that are pure translations (`shift=True`), one offset and one set
of weights per image (`xla.accumulate_shift`'s coverage and float arithmetic). A focal stack is one launch, its
layers an axis of the grid. Forward only. `integrate` takes it for concrete inputs on a GPU when
`PEEROPT_GPU_KERNEL=triton` and `triton` (>= 3.6) and `jax_triton` import (`available`); otherwise it runs the
Pallas kernel (`DEFAULT`: the Triton form becomes the default once it has been measured on a GPU against the
Pallas one, benchmarks/bench_triton.py). The variable is read when `integrate`'s program is traced: set it before
the first call of a process (a program already compiled keeps its kernel).

Both packages are imported on first use only: `import peeropt` never needs them.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

__all__ = ["DEFAULT", "ENV", "available", "kernel", "plane_sums"]

ENV = "PEEROPT_GPU_KERNEL"  # "pallas" forces the Pallas kernel, "triton" this one (an error where it cannot run)
DEFAULT = "pallas"  # the GPU kernel `integrate` runs when ENV is unset


@functools.cache
def kernel():
    """The Triton kernel (`triton_source.plane_sums_kernel`), or None where triton does not import. Without
    jax-triton it still runs under Triton's interpreter (`TRITON_INTERPRET=1` when `triton_source` is imported),
    as the tests do on a CPU."""
    try:
        from . import triton_source
    except Exception:  # noqa: BLE001 - any failure to import means "not available"
        return None
    return triton_source.plane_sums_kernel


@functools.cache
def _modules():
    """(triton, jax_triton, the kernel), or None where they do not import."""
    if kernel() is None:
        return None
    try:
        import jax_triton
        import triton
    except Exception:  # noqa: BLE001
        return None
    return triton, jax_triton, kernel()


def available() -> bool:
    """Whether `integrate` runs this kernel instead of the Pallas one: a GPU backend, `PEEROPT_GPU_KERNEL` (else
    `DEFAULT`) "triton", and the packages importable."""
    choice = os.environ.get(ENV, "").strip().lower() or DEFAULT
    if choice not in ("", "pallas", "triton"):
        raise ValueError(f"{ENV} must be 'pallas' or 'triton', got {choice!r}")
    if choice == "pallas" or jax.default_backend() != "gpu":
        return False
    if _modules() is None:
        if choice == "triton":
            raise RuntimeError(f"{ENV}=triton, but triton (>= 3.6) and jax-triton do not import here")
        return False
    return True


@functools.partial(jax.jit, static_argnames=("channels", "width", "height", "view_width", "view_height", "tile",
                                             "num_warps", "num_stages", "shift", "bitcast_bytes",
                                             "tile_test"))
def plane_sums(src, maps, hit, *, channels: int, width: int, height: int, view_width: int, view_height: int,
               tile: tuple[int, int] = (16, 32), num_warps: int = 4, num_stages: int = 3, shift: bool = False,
               bitcast_bytes: bool = False, tile_test: bool = False):
    """`pallas.plane_sums` (same arguments and result: (tuple of C sums, weight sum), each (Hv, Wv), or
    (K, Hv, Wv) for a stack of maps (K, N, 4, 3)) by the Triton kernel; `tile`: (rows, columns) of output pixels
    per program (powers of two); `num_warps`: Triton warps per program; `num_stages`: Triton's pipeline stages
    (3, as Pallas sets them); `bitcast_bytes`: the taps' bytes become floats by their bits, without the GPU's
    conversion instructions (`triton_source._channel`: the same sums bit for bit; in an sm_90 build of the general
    form, 3 channels, the loop has 5.75 conversions per sample instead of 17, and 115 instructions instead of 105:
    to be measured, benchmarks/bench_triton.py); `tile_test` (shift form): where a tile lies wholly inside an
    image, its pixels skip their own inside tests and index computations (the same sums bit for bit; the sm_90
    loop's instructions per sample, `benchmarks/sass_triton.py`, in BENCHMARKS.md)."""
    from .pallas import MAX_WORDS

    mods = _modules()
    if mods is None:
        raise RuntimeError("the Triton kernel needs triton (>= 3.6) and jax-triton")
    triton, jt, kern = mods
    if not 1 <= channels <= 4:
        raise ValueError(f"the kernel sums 1 to 4 packed channels, got {channels}")
    if src.size > MAX_WORDS:
        raise ValueError(f"the kernel indexes at most {MAX_WORDS} pixels with int32, got {src.size}")
    layered = maps.ndim == 4
    maps4 = maps if layered else maps[None]
    hit3 = hit if layered else hit[None]
    k_layers, n = maps4.shape[0], src.shape[0]
    th, tw = tile
    out = jax.ShapeDtypeStruct((channels + 1, k_layers, view_height, view_width), jnp.float32)
    grid = (k_layers, triton.cdiv(view_height, th), triton.cdiv(view_width, tw))
    sums = jt.triton_call(src.reshape(-1), maps4.reshape(-1).astype(jnp.float32),
                          hit3.reshape(-1).astype(jnp.int32), n, width, height, view_width, view_height, k_layers,
                          kernel=kern, out_shape=out, grid=grid, num_warps=num_warps, num_stages=num_stages,
                          CHANNELS=channels, TH=th, TW=tw, SHIFT=bool(shift),
                          BITCAST=bool(bitcast_bytes), TILE_TEST=bool(tile_test) and bool(shift))
    if not layered:
        sums = sums[:, 0]
    return tuple(sums[c] for c in range(channels)), sums[channels]
