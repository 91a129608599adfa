"""Benchmark: `refine_poses` on 30 grey images of 512 x 512 pixels, warm (after a first call has compiled).

A textured plane at 4 m seen by 30 cameras on a 25 cm line (exact renders); every pose but the middle one is
perturbed by 3 cm / 0.3 degrees (seeded) and refined with the default options on the true plane (levels 8, 4,
2: the finest level is 256 x 256). Prints the first call (compilation included), the best of `--repeat` warm
calls and the RMS translation error before and after.

    .venv/bin/python benchmarks/bench_refine.py [--repeat 3] [--images 30] [--size 512] [--levels 8,4,2]
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import jax
import numpy as np

from peeropt import Plane, RefinePosesOptions, plane_recording, random_texture, refine_poses
from peeropt._refine.options import LOSSES, TEMPLATES


def _rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of axis-angle vectors (N, 3)."""
    out = []
    for v in r:
        theta = float(np.linalg.norm(v))
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / max(theta, 1e-12)
        out.append(np.eye(3) + math.sin(theta) * k + (1 - math.cos(theta)) * k @ k)
    return np.stack(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="warm calls after the first (0: the first only)")
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--levels", default="8,4,2")
    ap.add_argument("--depth", default="auto", choices=("auto", "surface", "sweep"),
                    help="RefinePosesOptions.depth (auto: the sweep here, the recording has no masks)")
    ap.add_argument("--loss", default=RefinePosesOptions.loss, choices=LOSSES,
                    help="RefinePosesOptions.loss (default: the library's)")
    ap.add_argument("--template", default=RefinePosesOptions.template, choices=TEMPLATES,
                    help="RefinePosesOptions.template (default: the library's)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    rec, _ = plane_recording(width=args.size, height=args.size, samples=args.images, aperture=0.25, distance=4.0,
                             texture=random_texture(0, cell=0.02))
    rng = np.random.default_rng(0)
    n, v = len(rec), args.images // 2
    dt, dr = rng.normal(0, 0.03, (n, 3)), rng.normal(0, math.radians(0.3), (n, 3))
    dt[v], dr[v] = 0.0, 0.0
    noisy = rec.with_poses(rec.rotation @ _rodrigues(dr), rec.translation + dt)
    opts = RefinePosesOptions(levels=tuple(int(f) for f in args.levels.split(",")), depth=args.depth,
                              loss=args.loss, template=args.template)
    plane = Plane.at_distance(4.0)
    print(f"# recording rendered in {time.perf_counter() - t0:.1f} s", flush=True)
    t0 = time.perf_counter()
    out, rep = refine_poses(noisy, plane, options=opts)
    first = time.perf_counter() - t0
    print(f"# first call {first:.1f} s", flush=True)
    _stages("first call", rep)
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        out, rep = refine_poses(noisy, plane, options=opts)
        times.append(time.perf_counter() - t0)
    rms = lambda r: float(np.sqrt(np.mean(np.sum((r.translation - rec.translation) ** 2, axis=1))))  # noqa: E731
    print(f"# {platform.machine()}, jax {jax.__version__} on {jax.default_backend()}, {args.images} x "
          f"{args.size}^2 grey float32, levels {opts.levels}, depth {rep.depth}, best of {args.repeat}")
    print("| first call (s) | warm (s) | RMS translation error before / after (cm) | solver steps |")
    print("|---|---|---|---|")
    warm = f"{min(times):.1f}" if times else "-"
    print(f"| {first:.1f} | {warm} | {rms(noisy) * 100:.2f} / {rms(out) * 100:.2f} | {rep.steps} |")
    if times:
        _stages("last warm call", rep)


def _stages(what: str, rep) -> None:
    """The report's per-level stage seconds (`RefineReport.timings`), one line per level."""
    for t in rep.timings:
        print(f"# {what}, level {t['factor']:g}: images {t['level']:.2f} s, depth sweep {t['depth']:.2f} s, "
              f"objective {t['objective']:.2f} s, solve {t['solve']:.2f} s", flush=True)


if __name__ == "__main__":
    main()
