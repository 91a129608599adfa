"""Benchmark on a GPU: the GPU kernel written in Triton (`triton_kernel`, called through jax-triton) against the
Pallas form it replaces (`pallas.plane_sums`, JAX's deprecated Pallas Triton backend), on the same device arrays.

Data as bench_gpu.py: 300 images of 1080 x 1080 RGB uint8 (random pixels), a fronto-parallel plane at 20 m,
(a) cameras shifted and turned (general homographies), (b) the same images on parallel cameras (pure
translations: the shift form), (c) a 10-layer focal stack on (a). Each case times both kernels in alternated
rounds (`--rounds` of `--repeat` calls each, medians), after checking that they give the same sums (float
rounding) and the same weights. `--configs` adds tile shapes / warps of the Triton kernel (rows x columns x warps,
then "b" for its bitcast bytes, `triton_kernel.plane_sums(bitcast_bytes=True)`, and "t" for the shift form's
whole-tile test, `tile_test=True`).

    python benchmarks/bench_triton.py [--n 300 --size 1080 --repeat 20 --rounds 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_gpu import geometry_recording  # noqa: E402

import peeropt as po  # noqa: E402
from peeropt._integrate import api as _api  # noqa: E402
from peeropt._integrate import pallas as _pallas  # noqa: E402
from peeropt._integrate import triton_kernel as _triton  # noqa: E402
from peeropt._integrate import xla as _kernels  # noqa: E402


def _median_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def _inputs(rec, planes, view):
    src, packed, cams = _api._device_arrays(rec)
    vcam = rec.camera(view)
    maps, hits = [], []
    for p in planes:
        nv, dv = _api._view_plane(p, vcam, jnp.float32)
        maps.append(_kernels.plane_maps(cams, vcam, nv, dv, jnp.float32))
        hits.append(_api._view_points(p, vcam, jnp.float32)[1])
    if len(planes) == 1:
        return src, packed, maps[0], hits[0]
    return src, packed, jnp.stack(maps), jnp.stack(hits)


def _case(name: str, rec, planes, view, shift: bool, args, configs) -> None:
    src, packed, maps, hit = _inputs(rec, planes, view)
    s = rec.width
    kw = dict(channels=packed, width=s, height=rec.height, view_width=s, view_height=rec.height, shift=shift)
    fns = {"pallas (16x32)": lambda: _pallas.plane_sums(src, maps, hit, **kw)}
    for th, tw, warps, bits, whole in configs:
        if whole and not shift:
            continue
        label = f"triton ({th}x{tw}, {warps} warps{', bitcast bytes' if bits else ''}{', tile test' if whole else ''})"
        fns[label] = (lambda th=th, tw=tw, warps=warps, bits=bits, whole=whole: _triton.plane_sums(
            src, maps, hit, tile=(th, tw), num_warps=warps, bitcast_bytes=bits, tile_test=whole, **kw))
    ref = jax.block_until_ready(fns["pallas (16x32)"]())
    first = {}
    for label, fn in fns.items():
        t0 = time.perf_counter()
        got = jax.block_until_ready(fn())
        first[label] = time.perf_counter() - t0
        same_w = bool(np.array_equal(np.asarray(got[1]), np.asarray(ref[1])))
        diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(got[0], ref[0]))
        scale = float(jnp.max(ref[1]))
        print(f"{name} | {label}: weights equal {same_w}, max |sum diff| {diff:.4g} (sums of up to {scale:.0f} "
              f"samples of 0..255), first call {first[label]:.2f} s", flush=True)
    times = {label: [] for label in fns}
    for _ in range(args.rounds):
        for label, fn in fns.items():
            times[label].append(_median_ms(fn, args.repeat))
    base = float(np.median(times["pallas (16x32)"]))
    for label, ts in times.items():
        med = float(np.median(ts))
        print(f"| {name} | {label} | {min(ts):.3f}-{max(ts):.3f} | {med:.3f} | {med / base:.2f} x |", flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--size", type=int, default=1080)
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--layers", type=int, default=10)
    p.add_argument("--configs", nargs="+",
                   default=["16x32x4", "16x32x4b", "16x32x4t", "32x64x8", "32x64x8b", "32x64x8t", "32x64x8bt"],
                   help="Triton tile rows x columns x warps, then b: bytes to floats by their bits, t: the shift "
                        "form's whole-tile test (shift cases only)")
    p.add_argument("--only", nargs="+", default=["general", "shift", "stack"])
    args = p.parse_args(argv)
    if jax.default_backend() != "gpu" or _triton._modules() is None:
        raise SystemExit("needs a GPU and triton (>= 3.6) with jax-triton installed")
    import jax_triton
    import triton

    dev = jax.devices()[0]
    print(f"# {dev.device_kind}, jax {jax.__version__}, triton {triton.__version__}, "
          f"jax-triton {getattr(jax_triton, '__version__', '?')}")
    configs = []
    for c in args.configs:
        flags = c[len(c.rstrip("bt")):]
        configs.append(tuple(int(x) for x in c.rstrip("bt").split("x")) + ("b" in flags, "t" in flags))
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, size=(args.n, args.size, args.size, 3), dtype=np.uint8)
    view = args.n // 2
    plane = po.Plane.at_distance(20.0)
    print("| case | kernel | ms (round medians) | median ms | vs pallas |")
    print("|---|---|---|---|---|")
    if "general" in args.only or "stack" in args.only:
        rec = geometry_recording(images)
        if "general" in args.only:
            _case("general", rec, [plane], view, False, args, configs)
        if "stack" in args.only:
            layers = [po.Plane.at_distance(float(d)) for d in np.linspace(10.0, 40.0, args.layers)]
            _case(f"stack {args.layers}", rec, layers, view, False, args, configs)
    if "shift" in args.only:
        rec = geometry_recording(images, rotate_deg=0.0, z_jitter=0.0)
        assert _api._is_shift(rec, plane, rec.camera(view))
        _case("shift", rec, [plane], view, True, args, configs)


if __name__ == "__main__":
    main()
