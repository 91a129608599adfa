"""Planning 30 samples on a dense-foliage scene: first call (compilation) and warm calls, per stage."""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(robot: str = "polygon") -> None:
    import numpy as np

    import peeropt as po
    from peeropt import load_scene

    t0 = time.perf_counter()
    if robot == "polygon":
        a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        reach = po.PlanarReach(np.stack([0.138 * np.cos(a), 0.10 * np.sin(a)], 1), max_pan=np.radians(20))
    else:
        from peeropt import load_robot

        reach = load_robot(robot)
    load = time.perf_counter() - t0
    scene = load_scene(ROOT / "configs/scenes/dense_foliage.toml")
    rows = []
    for i, seed in enumerate((2, 7, 11)):
        t = time.perf_counter()
        p = po.plan(scene.replace(seed=seed), reach, samples=30)
        rows.append(("first" if i == 0 else "warm", seed, time.perf_counter() - t, p))
    print(f"reach: {robot} (load {load:.1f} s)")
    print(f"{'call':6} {'seed':>4} {'total s':>8}  stages (s)")
    for kind, seed, dt, p in rows:
        print(f"{kind:6} {seed:4d} {dt:8.2f}  " + ", ".join(f"{k} {v:.2f}" for k, v in p.timings.items()))
    warm = [dt for kind, _, dt, _ in rows if kind == "warm"]
    print(f"warm median {np.median(warm):.2f} s (target <= 60 s for 30 samples)")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "polygon")
