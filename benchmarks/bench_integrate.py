"""Benchmark: `peeropt.integrate` against an OpenCV `warpPerspective` + accumulate loop on the same recording.

Both integrate the same uint8 RGB images on the same focal plane (a fronto-parallel plane in the view frame) for
cameras that are shifted and rotated (general homographies), in the same process. The OpenCV loop is what a user
would otherwise write: warp each image into the view with the plane's homography (bilinear, WARP_INVERSE_MAP)
and accumulate into a float32 sum; the "+ coverage" variant also warps a mask so that it can divide by the number
of views that saw each pixel, which `integrate` always does. The ratio is peeropt's time over the faster OpenCV
variant (the one without coverage), so it is the conservative one.

    .venv/bin/python benchmarks/bench_integrate.py                 # 100 x 512^2 and 300 x 1080^2 RGB
    .venv/bin/python benchmarks/bench_integrate.py --cases 100x512x512 --repeat 5

Prints one table row per case: the best of `repeat` wall times after compilation (the three integrators run
in turn, so load from other processes hits them alike), ms per image, the wall-time ratios, the ratio of
process CPU time (median; both use every core they can), and the largest difference on pixels that every
image covers (grey levels).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import cv2
import jax
import numpy as np

import peeropt as po


def make_recording(n: int, height: int, width: int, *, distance: float = 20.0, seed: int = 0,
                   rotate_deg: float = 3.0, aperture: float = 2.0) -> po.Recording:
    """n smooth random uint8 RGB images on cameras spread over a square aperture, each turned by up to
    `rotate_deg` about all three axes (so every warp is a general homography with a sub-pixel shift)."""
    rng = np.random.default_rng(seed)
    images = np.empty((n, height, width, 3), np.uint8)
    for i in range(n):
        small = rng.uniform(0, 255, size=(height // 8 + 2, width // 8 + 2, 3)).astype(np.float32)
        big = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        images[i] = np.clip(big, 0, 255).astype(np.uint8)
    side = math.ceil(math.sqrt(n))
    gx, gy = np.meshgrid(np.linspace(-aperture / 2, aperture / 2, side), np.linspace(-aperture / 2, aperture / 2, side))
    # Rotated cameras also move along the axis a little; shift-only ones (rotate_deg 0) stay in one plane.
    t = np.stack([gx.ravel()[:n], gy.ravel()[:n], rng.uniform(-0.05, 0.05, n) * (rotate_deg > 0)], -1)
    angles = np.radians(rng.uniform(-rotate_deg, rotate_deg, size=(n, 3)))
    R = np.stack([np.asarray(po.rotation_xyz(*a)) for a in angles]).astype(np.float64)
    f = (width / 2) / math.tan(math.radians(50.0) / 2)
    return po.Recording(images=images, rotation=R, translation=t, fx=np.full(n, f), fy=np.full(n, f),
                        cx=np.full(n, (width - 1) / 2), cy=np.full(n, (height - 1) / 2))


def plane_homographies(rec: po.Recording, view: int, distance: float) -> np.ndarray:
    """(N, 3, 3) maps from view pixels to image pixels for the view-frame plane z = distance (float64)."""

    def K(i):
        return np.array([[rec.fx[i], 0, rec.cx[i]], [0, rec.fy[i], rec.cy[i]], [0, 0, 1.0]])

    Rv, cv = rec.rotation[view], rec.translation[view]
    n = np.array([0.0, 0.0, 1.0])
    out = []
    for i in range(len(rec)):
        # X_view on the plane: n.X = d, so X_world - c_i = (R_v + (c_v - c_i) n^T / d) X_view.
        M = rec.rotation[i].T @ (Rv + np.outer(cv - rec.translation[i], n) / distance)
        out.append(K(i) @ M @ np.linalg.inv(K(view)))
    return np.stack(out)


def opencv_integrate(images: np.ndarray, Hs: np.ndarray, coverage: bool) -> tuple[np.ndarray, np.ndarray]:
    n, h, w, c = images.shape
    acc = np.zeros((h, w, c), np.float32)
    cnt = np.zeros((h, w), np.float32)
    ones = np.ones((h, w), np.uint8)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for i in range(n):
        warped = cv2.warpPerspective(images[i], Hs[i], (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT)
        cv2.accumulate(warped, acc)
        if coverage:
            m = cv2.warpPerspective(ones, Hs[i], (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_CONSTANT)
            cv2.accumulate(m, cnt)
    return acc, cnt


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system


def interleaved_times(fns: dict, repeat: int) -> dict:
    """{name: (best wall seconds, median wall seconds, median process CPU seconds)} of each fn, run in turn so
    that load from other processes on the machine affects all of them alike."""
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            c0, t0 = _cpu_seconds(), time.perf_counter()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(_cpu_seconds() - c0)
    return {k: (min(wall[k]), float(np.median(wall[k])), float(np.median(cpu[k]))) for k in fns}


def run_case(n: int, h: int, w: int, repeat: int, distance: float = 20.0, rotate_deg: float = 3.0,
             **integrate_kw) -> dict:
    rec = make_recording(n, h, w, distance=distance, rotate_deg=rotate_deg)
    view = n // 2
    Hs = plane_homographies(rec, view, distance)
    plane = po.Plane.at_distance(distance)

    def ours():
        return jax.block_until_ready(po.integrate(rec, plane, view, **integrate_kw))

    t0 = time.perf_counter()
    out = ours()
    first = time.perf_counter() - t0
    times = interleaved_times({"ours": ours, "cv": lambda: opencv_integrate(rec.images, Hs, False),
                               "cvc": lambda: opencv_integrate(rec.images, Hs, True)}, repeat)
    acc, cnt = opencv_integrate(rec.images, Hs, True)
    weight = np.asarray(out.weight)
    full = (weight == n) & (cnt == n)
    diff = np.abs(np.asarray(out.image) - acc / n)[full]
    kind = "shift only" if rotate_deg == 0 else f"shift + rotation {rotate_deg:g} deg"
    return dict(case=f"{n} x {h}x{w} RGB, {kind}", first=first, times=times,
                ratio=times["ours"][0] / times["cv"][0], ratio_c=times["ours"][0] / times["cvc"][0],
                ratio_cpu=times["ours"][2] / times["cv"][2],
                diff=float(diff.max()) if diff.size else float("nan"), covered=float(full.mean()))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+", default=["100x512x512", "300x1080x1080"], help="N x H x W")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--rotate", type=float, nargs="+", default=[3.0, 0.0],
                   help="camera rotation in degrees (0: shift-only warps)")
    args = p.parse_args(argv)
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {jax.device_count()} jax device(s) "
          f"on {jax.default_backend()}, jax {jax.__version__}, OpenCV {cv2.__version__} "
          f"({cv2.getNumThreads()} threads)")
    print("| case | peeropt (s) | ms/image | OpenCV warp+acc (s) | + coverage (s) | ratio | ratio vs + coverage "
          "| CPU-time ratio | max diff (grey) | fully covered |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        n, h, w = (int(x) for x in case.split("x"))
        for rot in args.rotate:
            r = run_case(n, h, w, args.repeat, rotate_deg=rot)
            t = r["times"]
            print(f"| {r['case']} | {t['ours'][0]:.3f} | {1e3 * t['ours'][0] / n:.2f} | {t['cv'][0]:.3f} "
                  f"| {t['cvc'][0]:.3f} | {r['ratio']:.2f} | {r['ratio_c']:.2f} | {r['ratio_cpu']:.2f} "
                  f"| {r['diff']:.3f} | {r['covered']:.0%} |", flush=True)
    print(f"# load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
