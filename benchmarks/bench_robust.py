"""Benchmark: median and trimmed-mean integrals against the mean, same recording, same process.

30 grey uint8 images of 512 x 512 of a textured plane at 10 m (exact renders), the view the middle camera,
a plane slightly off focus. Prints the best of `--repeat` wall times after compilation for reduce = mean (the
default backend: the numba kernel on a CPU), mean on the points path (the robust path's geometry, XLA), median
and trimmed, and each one's ratio to the default mean.

    .venv/bin/python benchmarks/bench_robust.py [--repeat 5] [--images 30] [--size 512]
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import numpy as np

from peeropt import Plane, integrate, plane_recording, random_texture


def best(fn, repeat: int) -> float:
    fn()  # compile
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn().image)
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args()
    rec, _ = plane_recording(width=args.size, height=args.size, samples=args.images, aperture=1.0, distance=10.0,
                             texture=random_texture(0, cell=0.05), dtype=np.uint8)
    plane = Plane.at_distance(10.5)
    runs = {
        "mean (default backend)": lambda: integrate(rec, plane),
        "mean, points path (XLA)": lambda: integrate(rec, plane, method="points"),
        "median": lambda: integrate(rec, plane, reduce="median"),
        "trimmed (0.2)": lambda: integrate(rec, plane, reduce="trimmed"),
    }
    times = {k: best(fn, args.repeat) for k, fn in runs.items()}
    base = times["mean (default backend)"]
    print(f"# {platform.machine()}, jax {jax.__version__} on {jax.default_backend()}, "
          f"{args.images} x {args.size}^2 uint8, best of {args.repeat}")
    print("| reduce | seconds | ratio to the default mean |")
    print("|---|---|---|")
    for k, t in times.items():
        print(f"| {k} | {t:.3f} | {t / base:.2f} |")


if __name__ == "__main__":
    main()
