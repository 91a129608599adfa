"""Render speed: N views of W x H of scene configs after compilation (not a test).

    .venv/bin/python benchmarks/bench_render.py [--views 100] [--size 512x512] [--repeat 3] [SCENE.toml ...]

Prints, per scene, the bake + calibration time, the compile time and the best of `--repeat` timed renders of
all views (one compiled chunk size; the same path `simulate` takes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax

from peeropt._cameras import pinhole_from_fov
from peeropt._motions import horizontal_shift
from peeropt._render import _render_chunked, build_scene_model
from peeropt._scenes import load_scene

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ["dense_foliage", "fence_foliage", "car_behind_plants", "ducts_behind_plants"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", help="scene TOML files (default: four configs/scenes)")
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--size", default="512x512", help="WxH")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=8)
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    files = args.scenes or [ROOT / "configs" / "scenes" / f"{n}.toml" for n in DEFAULT]
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; {args.views} views of {w}x{h}")
    for f in files:
        scene = load_scene(f)
        intr = pinhole_from_fov(scene.camera.fov_deg, w, h)
        poses = horizontal_shift(0.15, args.views).T_start_camera
        t0 = time.perf_counter()
        model, cal = build_scene_model(scene, intr, poses)
        t_bake = time.perf_counter() - t0
        t0 = time.perf_counter()
        _render_chunked(model, poses[: args.chunk], intr, args.chunk, False)
        t_compile = time.perf_counter() - t0
        best = float("inf")
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            _render_chunked(model, poses, intr, args.chunk, False)
            best = min(best, time.perf_counter() - t0)
        print(f"{scene.name:28s} bake+calibrate {t_bake:5.2f} s  compile {t_compile:5.2f} s  "
              f"render {best:5.2f} s  ({args.views / best:6.1f} views/s; density {cal.density:.3f})")


if __name__ == "__main__":
    main()
