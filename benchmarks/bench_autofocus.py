"""Benchmark: plane autofocus of 30 grey images of 512 x 512 after compilation.

A textured plane at 10 m seen by 30 cameras on a 1 m line (exact renders, `peeropt._scenes.synthetic`), default
autofocus settings (TENV, detrended score, full-resolution polish on a 128 x 128 centre crop). Prints one row
per repeat: seconds (sweep / refine / polish / total), the number of integrator
evaluations (integrals computed), the sweep length and the error in pixels of disparity across the aperture.

    .venv/bin/python benchmarks/bench_autofocus.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import numpy as np

from peeropt import autofocus, plane_recording, random_texture


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args()
    distance, aperture = 10.0, 1.0
    rec, _ = plane_recording(width=args.size, height=args.size, samples=args.images, aperture=aperture,
                             distance=distance, texture=random_texture(0, cell=0.05), dtype=np.uint8)
    f = float(rec.fx[0])
    t0 = time.perf_counter()
    autofocus(rec)
    first = time.perf_counter() - t0
    print(f"# {platform.processor() or platform.machine()}, jax {jax.__version__} on {jax.default_backend()}, "
          f"{args.images} x {args.size}^2 uint8; first call (compilation) {first:.1f} s")
    print("| run | sweep s | refine s | polish s | total s | evaluations | sweep planes | downsample | error px |")
    print("|---|---|---|---|---|---|---|---|---|")
    totals = []
    for i in range(args.repeat):
        r = autofocus(rec)
        err = abs(1 / r.distance - 1 / distance) * f * aperture
        t = r.timings
        totals.append(t["total"])
        print(f"| {i} | {t['sweep']:.3f} | {t['refine']:.3f} | {t.get('polish', 0.0):.3f} | {t['total']:.3f} | "
              f"{r.evaluations} | "
              f"{len(r.sweep_distances)} | {r.downsample} | {err:.2f} |")
    print(f"median total {np.median(totals):.3f} s")


if __name__ == "__main__":
    main()
