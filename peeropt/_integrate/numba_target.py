"""The code generation target of peeropt's numba kernels: full-width AVX-512 vectors where the CPU has them.

LLVM's tuning for recent Intel cores ("prefer-256-bit") keeps its loop vectoriser at 256-bit vectors even where
the CPU runs 512-bit ones, and numba compiles for the host with that tuning. The CPU integrator's passes
(`peeropt._integrate.cpu`) and the layers search's kernels are loops of independent float32 lanes, which run
faster at full width: the integrator's kernel took 0.61 s with 256-bit and 0.41 s with 512-bit vectors for
300 images of 1080 x 1080 on the 2-core development VM, with bitwise the same sums (BENCHMARKS.md).

`use_wide_vectors()` asks numba to generate code for the host's own features without that preference. It must
run before numba compiles anything in the process (numba reads the setting once, when it first compiles); the
kernels' modules call it on import. It changes nothing when the CPU lacks AVX-512 (F, BW, DQ, VL), when
NUMBA_CPU_NAME or NUMBA_CPU_FEATURES are set (the user's choice stands), or when PEEROPT_NUMBA_WIDE=0. The
on-disk cache of compiled kernels is keyed by the features, so code compiled either way is never mixed.
"""

from __future__ import annotations

import os

__all__ = ["use_wide_vectors", "AVX512"]

AVX512 = ("avx512f", "avx512bw", "avx512dq", "avx512vl")
_DONE = False


def use_wide_vectors() -> bool:
    """Let numba vectorise at 512 bits on AVX-512 CPUs (see the module docstring); whether the setting is on."""
    global _DONE
    import numba
    from numba.core import codegen

    if _DONE:
        return numba.config.CPU_FEATURES is not None and numba.config.CPU_FEATURES.endswith(",-prefer-256-bit")
    _DONE = True
    if os.environ.get("PEEROPT_NUMBA_WIDE", "1") == "0":
        return False
    if "NUMBA_CPU_FEATURES" in os.environ or "NUMBA_CPU_NAME" in os.environ or numba.config.CPU_FEATURES:
        return False
    features = codegen.get_host_cpu_features()
    have = {f[1:] for f in features.split(",") if f.startswith("+")}
    if not all(f in have for f in AVX512):
        return False
    numba.config.CPU_FEATURES = features + ",-prefer-256-bit"
    return True
