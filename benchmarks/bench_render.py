"""Render speed: N views of W x H of scene configs after compilation (not a test).

    .venv/bin/python benchmarks/bench_render.py [--views 100] [--size 512x512] [--repeat 3] [SCENE.toml ...]

Prints, per scene, the bake + calibration time, the compile time and the best of `--repeat` timed renders of
all views (one compiled chunk size; the same path `simulate` takes), as wall time and as the process's CPU
time (the renderer runs on one core, so on a shared, loaded machine the CPU time is the honest number).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if "--devices" in sys.argv:  # must be set before jax starts: one CPU device per core, rendering in parallel
    _n = sys.argv[sys.argv.index("--devices") + 1]
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_n}"

import jax  # noqa: E402

from peeropt import (  # noqa: E402
    build_scene_model,
    horizontal_shift,  # noqa: E402
    load_scene,  # noqa: E402
    pinhole_from_fov,  # noqa: E402
    render_chunked,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["dense_foliage", "fence_foliage", "car_behind_plants", "ducts_behind_plants"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", help="scene TOML files (default: four configs/scenes)")
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--size", default="512x512", help="WxH")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--devices", type=int, default=1, help="CPU devices to spread the chunks over (1)")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    files = args.scenes or [ROOT / "configs" / "scenes" / f"{n}.toml" for n in DEFAULT]
    print(f"jax {jax.__version__} on {len(jax.devices())} {jax.devices()[0].platform} device(s); "
          f"{args.views} views of {w}x{h}")
    for f in files:
        scene = load_scene(f)
        intr = pinhole_from_fov(scene.camera.fov_deg, w, h)
        poses = horizontal_shift(0.15, args.views).T_start_camera
        t0 = time.perf_counter()
        model, cal = build_scene_model(scene, intr, poses)
        t_bake = time.perf_counter() - t0
        t0 = time.perf_counter()
        render_chunked(model, poses[: args.chunk * len(jax.devices())], intr, args.chunk)
        t_compile = time.perf_counter() - t0
        best, best_cpu = float("inf"), float("inf")
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            render_chunked(model, poses, intr, args.chunk)
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
        print(f"{scene.name:28s} bake+calibrate {t_bake:5.2f} s  compile {t_compile:5.2f} s  "
              f"render {best:5.2f} s wall, {best_cpu:5.2f} s CPU  ({args.views / best:6.1f} views/s; "
              f"density {cal.density:.3f})")


if __name__ == "__main__":
    main()
