"""The first `peeropt.integrate` call of a process: what a user waits for before the first picture.

    python benchmarks/bench_first_call.py [--n 300 --size 1080] [--compile-cache DIR]

In one fresh process: the first call on a recording of random uint8 RGB images (the data of bench_gpu.py:
shifted and rotated cameras, a fronto-parallel plane at 20 m), a second call on the same recording, the first
call on another recording of the same shapes with other poses (a new recording reuses the compilations), the
first call at another plane, and the median of warm calls as the baseline. With `--compile-cache DIR` JAX's
persistent compilation cache is on in DIR (as every command of the command line has it): run twice with the
same DIR, and the second run's first call is a fresh process's with the cache filled.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_gpu import geometry_recording, timed  # noqa: E402

import peeropt as po  # noqa: E402
from peeropt._cli.compile_cache import enable_compile_cache  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--size", type=int, default=1080)
    p.add_argument("--repeat", type=int, default=10)
    p.add_argument("--compile-cache", metavar="DIR", help="JAX's persistent compilation cache in DIR")
    args = p.parse_args(argv)
    if args.compile_cache:
        os.environ["PEEROPT_COMPILE_CACHE"] = args.compile_cache
        enable_compile_cache("bench_first_call")
    n, s = args.n, args.size
    images = np.random.default_rng(1).integers(0, 256, size=(n, s, s, 3), dtype=np.uint8)
    rec = geometry_recording(images)
    other = geometry_recording(images, seed=1)
    plane = po.Plane.at_distance(20.0)
    view = n // 2

    def once(r, pl):
        t0 = time.perf_counter()
        po.integrate(r, pl, view).image.block_until_ready()
        return time.perf_counter() - t0

    cache = args.compile_cache or "off"
    print(f"# {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, {n} x {s}^2 uint8 RGB,"
          f" compilation cache {cache}")
    rows = [("first call of the process", once(rec, plane)),
            ("second call, same recording", once(rec, plane)),
            ("first call, another recording of the same shapes", once(other, plane)),
            ("first call at another plane (25 m)", once(rec, po.Plane.at_distance(25.0)))]
    warm = timed(lambda: po.integrate(rec, plane, view).image.block_until_ready(), args.repeat, lambda: None)
    print("| call | seconds | x warm |")
    print("|---|---|---|")
    for name, t in rows:
        print(f"| {name} | {t:.3f} | {t / warm:.0f} |")
    print(f"| warm (median of {args.repeat}) | {warm:.4f} | 1 |")


if __name__ == "__main__":
    main()
