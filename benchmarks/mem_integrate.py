"""Peak memory of `peeropt.integrate` on the CPU, relative to the input images and the output.

Runs one integral in this process and reports the growth of the resident set (peak during the call, above
what the process held once the recording existed and everything was compiled on another recording of the same
shapes), which is what `integrate` itself allocates: the accumulators and the output on the CPU, where the
kernels read the images as stored (the XLA and Pallas paths add their packed copy of the images). The
resident set is an upper bound: freed memory that the allocator keeps counts too.

    .venv/bin/python benchmarks/mem_integrate.py 300 1080 1080 [--rotate 3]
"""

from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_integrate import make_recording  # noqa: E402

import peeropt as po  # noqa: E402


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def reset_peak() -> None:
    """Reset the kernel's high-water mark of the resident set (Linux: VmHWM)."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def peak_rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("n", type=int)
    p.add_argument("height", type=int)
    p.add_argument("width", type=int)
    p.add_argument("--rotate", type=float, default=3.0)
    p.add_argument("--surface", choices=["plane", "half-sphere"], default="plane")
    args = p.parse_args(argv)
    rec = make_recording(args.n, args.height, args.width, rotate_deg=args.rotate)
    surf = po.Plane.at_distance(20.0) if args.surface == "plane" else po.HalfSphere.create(20.0, sx=60, sy=60, sz=5)
    # Compile on another recording of the same shapes first, so that compiler memory is not counted.
    warm = make_recording(args.n, args.height, args.width, rotate_deg=args.rotate, seed=1)
    jax.block_until_ready(po.integrate(warm, surf, args.n // 2))
    del warm
    import gc

    gc.collect()
    reset_peak()
    base = rss_bytes()
    out = jax.block_until_ready(po.integrate(rec, surf, args.n // 2))
    peak = peak_rss_bytes()
    images = rec.images.nbytes
    output = out.image.nbytes + out.weight.nbytes
    extra = max(peak - base, 0)
    print(f"| {args.n} x {args.height}x{args.width} RGB, {args.surface} | input {images / 1e6:.0f} MB | output "
          f"{output / 1e6:.1f} MB | integrate's peak growth {extra / 1e6:.0f} MB = {extra / images:.2f} x input "
          f"| limit 2 x input + output = {(2 * images + output) / 1e6:.0f} MB |")


if __name__ == "__main__":
    main()
