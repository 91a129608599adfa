"""Benchmark on a GPU: `peeropt.integrate` and `focal_stack` against a PyTorch `grid_sample` integrator.

300 images of 1080 x 1080 RGB uint8 (random pixels; the cost does not depend on them), cameras shifted and
rotated (general homographies, as in bench_integrate.py), a fronto-parallel focal plane, everything already on
the device. Measured in the same process: the card's copy bandwidth (a device-to-device read + write of the
images), peeropt's integral for several chunk sizes, a 10-layer focal stack, and PyTorch's `grid_sample` over
chunks of 30 images (bilinear, align_corners=True, zero padding, a coverage count from the sample coordinates).

    python benchmarks/bench_gpu.py [--n 300 --size 1080 --repeat 20]

Timings are medians of `repeat` runs after a warm-up (compilation excluded), synchronised on the device.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_integrate import plane_homographies  # noqa: E402

import peeropt as po  # noqa: E402


def geometry_recording(images: np.ndarray, *, rotate_deg: float = 3.0, aperture: float = 2.0, seed: int = 0,
                       z_jitter: float = 0.05):
    """Cameras on a square grid of `aperture` metres, turned by up to `rotate_deg` about each axis and moved by
    up to `z_jitter` m along their axes (both 0: pure translations of the view on fronto-parallel planes)."""
    n, h, w, _ = images.shape
    rng = np.random.default_rng(seed)
    side = math.ceil(math.sqrt(n))
    gx, gy = np.meshgrid(np.linspace(-aperture / 2, aperture / 2, side), np.linspace(-aperture / 2, aperture / 2, side))
    t = np.stack([gx.ravel()[:n], gy.ravel()[:n], rng.uniform(-z_jitter, z_jitter, n)], -1)
    angles = np.radians(rng.uniform(-rotate_deg, rotate_deg, size=(n, 3)))
    R = np.stack([np.asarray(po.rotation_xyz(*a)) for a in angles]).astype(np.float64)
    f = (w / 2) / math.tan(math.radians(50.0) / 2)
    return po.Recording(images=images, rotation=R, translation=t, fx=np.full(n, f), fy=np.full(n, f),
                        cx=np.full(n, (w - 1) / 2), cy=np.full(n, (h - 1) / 2))


def timed(fn, repeat: int, sync) -> float:
    fn()
    sync()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def torch_integrator(images_u8, Hs, chunk: int = 30):
    """A PyTorch grid_sample integrator: returns fn() -> (sum (3, H, W), count (H, W))."""
    import torch

    dev = torch.device("cuda")
    x = torch.from_numpy(images_u8).to(dev).permute(0, 3, 1, 2).contiguous()  # (N, 3, H, W) uint8
    n, c, h, w = x.shape
    Ht = torch.from_numpy(Hs).to(dev, torch.float32)
    vv, uu = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                            torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    p = torch.stack([uu, vv, torch.ones_like(uu)], -1).reshape(-1, 3)

    def run():
        acc = torch.zeros((c, h, w), device=dev)
        cnt = torch.zeros((h, w), device=dev)
        for s in range(0, n, chunk):
            q = p @ Ht[s:s + chunk].transpose(1, 2)  # (k, HW, 3)
            z = q[..., 2]
            u, v = q[..., 0] / z, q[..., 1] / z
            ok = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            grid = torch.stack([2 * u / (w - 1) - 1, 2 * v / (h - 1) - 1], -1).reshape(-1, h, w, 2)
            out = torch.nn.functional.grid_sample(x[s:s + chunk].float(), grid, mode="bilinear",
                                                  padding_mode="zeros", align_corners=True)
            m = ok.reshape(-1, 1, h, w).float()
            acc += (out * m).sum(0)
            cnt += m.sum((0, 1))
        return acc, cnt

    return run, torch.cuda.synchronize


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--size", type=int, default=1080)
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--chunks", type=int, nargs="+", default=[10])
    p.add_argument("--kernels", nargs="+", default=["256x1", "256x2", "256x4", "128x2", "512x2"],
                   help="Pallas block size x images per loop step")
    p.add_argument("--layers", type=int, default=10)
    p.add_argument("--no-torch", action="store_true")
    args = p.parse_args(argv)
    n, s = args.n, args.size
    dev = jax.devices()[0]
    print(f"# {dev.device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, size=(n, s, s, 3), dtype=np.uint8)
    rec = geometry_recording(images)
    distance = 20.0
    plane = po.Plane.at_distance(distance)
    view = n // 2
    jsync = lambda: None  # every timed function blocks on its own outputs
    nbytes = images.nbytes

    rows = []
    stats0 = dev.memory_stats() or {}

    def add(name, fn, repeat=args.repeat):
        t0 = time.perf_counter()
        fn()
        first = time.perf_counter() - t0
        rows.append((name, timed(fn, repeat, jsync), first))

    from peeropt._integrate.api import choose_method

    auto = choose_method(rec, plane, rec.camera(view))
    add("peeropt.integrate (auto: pallas kernel)", lambda: po.integrate(rec, plane, view).image.block_until_ready())
    stats1 = dev.memory_stats() or {}
    # The kernel alone at other block sizes (same maps, no host-side checks).
    # Kernel-level timing reads the backends directly: the public API has no "kernel alone".
    from peeropt._integrate import api as _api
    from peeropt._integrate import pallas as _pallas
    from peeropt._integrate import xla as _kernels
    src, packed, cams = _api._device_arrays(rec)
    vcam = rec.camera(view)
    nv, dv = _api._view_plane(plane, vcam, jnp.float32)
    maps = _kernels.plane_maps(cams, vcam, nv, dv, jnp.float32)
    hit = jnp.ones((s, s), bool)
    for cfg in args.kernels if jax.default_backend() == "gpu" else []:
        block, unroll = (int(a) for a in cfg.split("x"))
        add(f"pallas kernel alone, block={block} unroll={unroll}", lambda block=block, unroll=unroll:
            jax.block_until_ready(_pallas.plane_sums(src, maps, hit, channels=3, width=s, height=s, view_width=s,
                                                     view_height=s, block=block, unroll=unroll, tile=None)))
    for chunk in args.chunks:
        add(f"peeropt.integrate method=plane (XLA) chunk={chunk}",
            lambda chunk=chunk: po.integrate(rec, plane, view, chunk=chunk, method="plane").image.block_until_ready())
    dists = list(np.linspace(10.0, 40.0, args.layers))
    add(f"focal_stack {args.layers} layers (auto: pallas)",
        lambda: po.focal_stack(rec, dists, view).image.block_until_ready(), max(3, args.repeat // 2))
    add(f"focal_stack {args.layers} layers method=plane (XLA) chunk=10",
        lambda: po.focal_stack(rec, dists, view, chunk=10, method="plane").image.block_until_ready(), 3)
    curved = po.HalfSphere.create(distance, sx=60.0, sy=60.0, sz=5.0)
    add("integrate HalfSphere (points, XLA) chunk=10",
        lambda: po.integrate(rec, curved, view, chunk=10).image.block_until_ready())

    t_torch = float("nan")
    diff = float("nan")
    if not args.no_torch:
        Hs = plane_homographies(rec, view, distance)
        run, tsync = torch_integrator(images, Hs)
        t_torch = timed(run, args.repeat, tsync)
        acc, cnt = run()
        ref = (acc / cnt.clamp(min=1)).permute(1, 2, 0).cpu().numpy()
        out = po.integrate(rec, plane, view)
        full = (np.asarray(out.weight) == n) & (cnt.cpu().numpy() == n)
        diff = float(np.abs(np.asarray(out.image) - ref)[full].max())
    xla = po.integrate(rec, plane, view, chunk=10, method="plane")
    auto_out = po.integrate(rec, plane, view)
    same = np.asarray(xla.weight) == np.asarray(auto_out.weight)
    print(f"pallas vs XLA plane path: same weight on {same.mean():.4%} of pixels, max |diff| there "
          f"{float(np.abs(np.asarray(xla.image) - np.asarray(auto_out.image))[same].max()):.4f} grey levels")

    # The card's copy bandwidth: read and write the images once (device to device).
    x = src  # the packed images (int32): a read and a write of 1.4 GB
    copy = jax.jit(lambda a: a ^ jnp.int32(1))
    t_copy = timed(lambda: copy(x).block_until_ready(), args.repeat, jsync)
    bw_copy = 2 * x.nbytes / t_copy
    print(f"copy of {x.nbytes / 1e9:.2f} GB: {t_copy * 1e3:.3f} ms = {bw_copy / 1e12:.2f} TB/s (read + write)")

    print(f"\n{n} x {s}x{s} RGB uint8 on {dev.device_kind}; bytes that must move: the images once, "
          f"{nbytes / 1e9:.3f} GB (uint8), {n * s * s * 4 / 1e9:.3f} GB as packed int32")
    print("| what | ms | vs torch grid_sample | bandwidth (packed bytes / time) | of copy bandwidth "
          "| compile+first (s) |")
    print("|---|---|---|---|---|---|")
    packed_bytes = n * s * s * 4
    for name, t, first in rows:
        per = packed_bytes / t * (args.layers if name.startswith("focal") else 1)
        print(f"| {name} | {t * 1e3:.3f} | {t_torch / t:.2f}x | {per / 1e12:.2f} TB/s | {per / bw_copy:.0%} "
              f"| {first:.1f} |")
    print(f"| torch grid_sample chunks of 30 | {t_torch * 1e3:.3f} | 1.00x | | | |")
    print(f"\nauto method chosen by integrate: {auto} -> pallas on a GPU; max |peeropt - torch| on fully covered "
          f"pixels: {diff:.4f} grey levels")
    peak = stats1.get("peak_bytes_in_use")
    if peak:
        print(f"device memory: peak {peak / 1e9:.2f} GB in use after the integrals (before: "
              f"{stats0.get('peak_bytes_in_use', 0) / 1e9:.2f} GB; images {nbytes / 1e9:.2f} GB uint8, kept as "
              f"{packed_bytes / 1e9:.2f} GB packed)")


if __name__ == "__main__":
    main()
