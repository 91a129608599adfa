"""Benchmark: plane autofocus of 30 grey images of 512 x 512 after compilation.

A textured plane at 10 m seen by 30 cameras on a 1 m line (exact renders, `peeropt._scenes.synthetic`), default
autofocus settings, each search in the same run: "sharpness" (the baseline: TENV, detrended score, full-resolution
polish on a 128 x 128 centre crop), "layers" (the consistency layers, the default) and "combined" (both, the farther
result); the layers search twice, with the tight spreads of the XLA path (the accelerators' path) and of the default
path of the machine (on the CPU the numba kernel, `peeropt._autofocus.spread_cpu`), and once more with the
split-aperture detector (`split=True`). Prints one row per search and
repeat: seconds (total), the integrals or planes evaluated, the sweep length and the error in pixels of disparity
across the aperture; then each search's median and its ratio to the sharpness search's.

    .venv/bin/python benchmarks/bench_autofocus.py [--repeat 5]

`--compile-cache DIR` turns JAX's persistent compilation cache on in DIR (as every `peeropt` command does by
default): run twice in fresh processes, the second run's "first" rows are the first calls with the cache warm.
`--profile` prints the functions of one more warm call of each search by cumulative time (cProfile).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import time

import jax
import numpy as np

from peeropt import autofocus, plane_recording, random_texture
from peeropt._autofocus import layers
from peeropt._cli.compile_cache import enable_compile_cache


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--only", nargs="+", choices=("sharpness", "layers-xla", "layers", "layers-split", "combined"),
                    help="only these searches (layers: the default search; -xla: with the XLA spreads; -split: "
                         "split=True)")
    ap.add_argument("--compile-cache", metavar="DIR", help="JAX's persistent compilation cache in DIR")
    ap.add_argument("--profile", action="store_true", help="cProfile one more warm call of each search")
    ap.add_argument("--spread-batching", choices=("map", "vmap"), default="map",
                    help="layers.SPREAD_BATCHING: the XLA spreads' planes one by one or all of a batch at once")
    args = ap.parse_args()
    layers.SPREAD_BATCHING = args.spread_batching
    if args.compile_cache:
        os.environ["PEEROPT_COMPILE_CACHE"] = args.compile_cache
        enable_compile_cache("bench_autofocus")
    distance, aperture = 10.0, 1.0
    rec, _ = plane_recording(width=args.size, height=args.size, samples=args.images, aperture=aperture,
                             distance=distance, texture=random_texture(0, cell=0.05), dtype=np.uint8)
    f = float(rec.fx[0])
    print(f"# {platform.processor() or platform.machine()}, jax {jax.__version__} on {jax.default_backend()}, "
          f"{args.images} x {args.size}^2 uint8")
    print("| search | run | total s | evaluations | sweep planes | downsample | error px |")
    print("|---|---|---|---|---|---|---|")
    medians = {}
    runs = {"sharpness": ("sharpness", None, False), "layers-xla": ("layers", "xla", False),
            "layers": ("layers", None, False), "layers-split": ("layers", None, True),
            "combined": ("combined", None, False)}
    for search, spreads, split in (runs[k] for k in runs if not args.only or k in args.only):
        layers.SPREAD_METHOD = spreads
        name = search if spreads is None else f"{search} ({spreads} spreads)"
        name += " + split" if split else ""
        t0 = time.perf_counter()
        autofocus(rec, search=search, split=split)
        first = time.perf_counter() - t0
        print(f"| {name} | first (compilation) | {first:.3f} | | | | |")
        totals = []
        for i in range(args.repeat):
            r = autofocus(rec, search=search, split=split)
            err = abs(1 / r.distance - 1 / distance) * f * aperture
            totals.append(r.timings["total"])
            print(f"| {name} | {i} | {r.timings['total']:.3f} | {r.evaluations} | {len(r.sweep_distances)} | "
                  f"{r.downsample} | {err:.2f} |")
        medians[name] = float(np.median(totals))
        print(f"# {name}, the last run's stages: " + ", ".join(f"{k} {v:.3f} s" for k, v in r.timings.items()))
        if args.profile:
            prof = cProfile.Profile()
            prof.runcall(autofocus, rec, search=search, split=split)
            print(f"## profile of one warm call: {name}")
            pstats.Stats(prof).sort_stats("cumulative").print_stats(40)
    layers.SPREAD_METHOD = None
    base = medians.get("sharpness")
    for search, m in medians.items():
        ratio = f" ({m / base:.2f} x sharpness)" if base else ""
        print(f"median total {search}: {m:.3f} s{ratio}")


if __name__ == "__main__":
    main()
