"""The Pallas plane kernel launched alone for Nsight Compute: bench_gpu.py's data (300 x 1080^2 random RGB
uint8, shifted and rotated cameras, a plane at 20 m), one warm-up launch, then the launches to profile.

    ncu --clock-control none -k regex:peeropt --launch-skip 1 --launch-count 1 --set full -o kernel \\
        python benchmarks/ncu_kernel.py [--layers 10 --layers-per-program 5 --tile 8 32]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_gpu import geometry_recording  # noqa: E402

import peeropt as po  # noqa: E402
from peeropt._integrate import api as _integrate  # noqa: E402
from peeropt._integrate import pallas as _pallas  # noqa: E402
from peeropt._integrate import xla as _kernels  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--size", type=int, default=1080)
    p.add_argument("--layers", type=int, default=1, help="focal-stack layers (1: one integral)")
    p.add_argument("--layers-per-program", type=int, default=1)
    p.add_argument("--tile", type=int, nargs=2, default=(16, 32))
    p.add_argument("--launches", type=int, default=2)
    args = p.parse_args(argv)
    n, s = args.n, args.size
    images = np.random.default_rng(1).integers(0, 256, size=(n, s, s, 3), dtype=np.uint8)
    rec = geometry_recording(images)
    plane = po.Plane.at_distance(20.0)
    cam = _integrate.resolve_view(rec, n // 2)
    src, _, cams = _integrate._device_arrays(rec)
    nv, _ = _integrate._view_plane(plane, cam, jnp.float32)
    hit = _integrate._view_points(plane, cam, jnp.float32)[1]
    depths = jnp.asarray(np.linspace(10.0, 40.0, args.layers) if args.layers > 1 else [20.0], jnp.float32)
    maps = jax.vmap(lambda d: _kernels.plane_maps(cams, cam, nv, d, jnp.float32))(depths)
    hits = jnp.broadcast_to(hit, (args.layers,) + hit.shape)
    if args.layers == 1:
        maps, hits = maps[0], hits[0]
    kw = dict(channels=3, width=s, height=s, view_width=s, view_height=s, tile=tuple(args.tile),
              layers_per_program=args.layers_per_program)
    for _ in range(args.launches):
        jax.block_until_ready(_pallas.plane_sums(src, maps, hits, **kw))
    print(f"{args.launches} launches of {kw}")


if __name__ == "__main__":
    main()
