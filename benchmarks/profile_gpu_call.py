"""Where the time of one `peeropt.integrate` call goes on a GPU: each host-side step and each device stage timed
alone (medians after a warm-up, synchronised), next to the whole call and the Pallas kernel alone.

    python benchmarks/profile_gpu_call.py [--n 300 --size 1080 --repeat 20]

Same data as bench_gpu.py (random uint8 RGB, shifted and rotated cameras, a fronto-parallel plane at 20 m).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_gpu import geometry_recording, timed  # noqa: E402

import peeropt as po  # noqa: E402
from peeropt._integrate import api as _integrate  # noqa: E402
from peeropt._integrate import pallas as _pallas  # noqa: E402
from peeropt._integrate import xla as _kernels  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--size", type=int, default=1080)
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--layers", type=int, default=10)
    args = p.parse_args(argv)
    n, s = args.n, args.size
    print(f"# {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    images = np.random.default_rng(1).integers(0, 256, size=(n, s, s, 3), dtype=np.uint8)
    rec = geometry_recording(images)
    plane = po.Plane.at_distance(20.0)
    view = n // 2
    jsync = lambda: None  # every timed function blocks on its own outputs  # noqa: E731
    rows = []

    def add(name, fn, repeat=args.repeat):
        t0 = time.perf_counter()
        fn()
        jsync()
        first = time.perf_counter() - t0
        rows.append((name, timed(fn, repeat, jsync), first))
        print(f"  {name}: {rows[-1][1] * 1e3:.3f} ms (first call {first:.2f} s)", flush=True)  # if cut short

    add("integrate (whole call)", lambda: po.integrate(rec, plane, view).image.block_until_ready())
    cam = _integrate.resolve_view(rec, view)
    add("  resolve_view", lambda: _integrate.resolve_view(rec, view))
    add("  _check_surface", lambda: _integrate._check_surface(plane, cam))
    add("  _resolve_alpha", lambda: _integrate._resolve_alpha(rec, None))
    add("  choose_method", lambda: _integrate.choose_method(rec, plane, cam, "auto"))
    add("  _device_arrays", lambda: _integrate._device_arrays(rec))
    src, packed, cams = _integrate._device_arrays(rec)
    gpu = jax.default_backend() == "gpu"
    core = "pallas" if gpu else "plane"
    add(f"  _integrate_core ({core})", lambda: _integrate._integrate_core(
        src, packed, s, s, cams, cam, plane, None, 10 if gpu else 1, core).image.block_until_ready())
    nv, dv = _integrate._view_plane(plane, cam, jnp.float32)
    maps_fn = jax.jit(lambda c, v: _kernels.plane_maps(c, v, nv, dv, jnp.float32))
    add("    plane_maps (jit)", lambda: maps_fn(cams, cam).block_until_ready())
    hit_fn = jax.jit(lambda v: _integrate._view_points(plane, v, jnp.float32)[1])
    add("    hit mask (jit)", lambda: hit_fn(cam).block_until_ready())
    maps = maps_fn(cams, cam)
    hit = hit_fn(cam)
    kw = dict(channels=3, width=s, height=s, view_width=s, view_height=s)
    if gpu:
        add("    kernel alone (default: 16x32 tiles)",
            lambda: jax.block_until_ready(_pallas.plane_sums(src, maps, hit, **kw)))
        sums = _pallas.plane_sums(src, maps, hit, **kw)
    else:
        sums = (jnp.zeros((s, s)),) * 3, jnp.ones((s, s))
    norm = jax.jit(lambda sm, w: _integrate._normalise(jnp.stack(sm, -1), w))
    add("    normalise (jit)", lambda: jax.block_until_ready(norm(*sums)))
    if gpu:
        variants = [dict(tile=None), dict(tile=(16, 32)), dict(tile=(16, 32), masked=True)]
        variants += [dict(tile=(16, 32), unroll=u, num_warps=w) for u in (1, 3, 4) for w in (2, 4)]
        variants += [dict(tile=(32, 32), num_warps=4), dict(tile=(8, 32), num_warps=2), dict(tile=(16, 64), unroll=1),
                     dict(tile=(16, 32), num_warps=2, masked=True)]
        # 8-bit fixed-point weights and integer sums (`fixed`), at the launch shapes that matter.
        variants += [dict(fixed=True), dict(fixed=True, masked=True), dict(fixed=True, tile=None)]
        variants += [dict(fixed=True, unroll=u, num_warps=w) for u in (1, 4) for w in (2, 4, 8)]
        variants += [dict(fixed=True, tile=(32, 32), num_warps=8), dict(fixed=True, tile=(8, 32), num_warps=2),
                     dict(fixed=True, ablate=("divide",))]
        # Stages left out (wrong sums, for timing only): what each costs is the difference to the default.
        variants += [dict(ablate=a) for a in (("unpack",), ("taps",), ("divide",), ("unpack", "taps"),
                                              ("unpack", "taps", "divide"), ("loop",))]
        for v in variants:
            add(f"    kernel {v or 'default'}", lambda v=v: jax.block_until_ready(
                _pallas.plane_sums(src, maps, hit, **v, **kw)))
        dl = jnp.asarray(np.linspace(10.0, 40.0, args.layers), jnp.float32)
        mk = jax.jit(jax.vmap(lambda d: _kernels.plane_maps(cams, cam, nv, d, jnp.float32)))
        maps_k = mk(dl)
        hit_k = jnp.broadcast_to(hit, (args.layers,) + hit.shape)
        add(f"    stack kernel {args.layers} layers, one launch (256x2)", lambda: jax.block_until_ready(
            _pallas.plane_sums(src, maps_k, hit_k, tile=None, **kw)))
        for v in [dict(tile=(16, 32)), dict(tile=(8, 64)), dict(tile=(32, 32), num_warps=8),
                  dict(tile=(16, 32), layers_per_program=2), dict(tile=(8, 32), layers_per_program=2),
                  dict(tile=(8, 32), layers_per_program=5), dict(tile=(8, 32), layers_per_program=5, num_warps=2),
                  dict(tile=(4, 32), layers_per_program=10), dict(tile=(8, 32), layers_per_program=10, num_warps=8),
                  dict(tile=(8, 32), layers_per_program=5, unroll=1)]:
            add(f"    stack kernel {args.layers} layers, one launch, {v}", lambda v=v:
                jax.block_until_ready(_pallas.plane_sums(src, maps_k, hit_k, **v, **kw)))
        for v in [dict(tile=(16, 32), fixed=True), dict(tile=(8, 32), fixed=True, num_warps=2)]:
            add(f"    stack kernel {args.layers} layers, one launch, {v}", lambda v=v:
                jax.block_until_ready(_pallas.plane_sums(src, maps_k, hit_k, **v, **kw)))
        ref = _pallas.plane_sums(src, maps, hit, tile=None, **kw)
        fx = _pallas.plane_sums(src, maps, hit, fixed=True, **kw)
        fl = _pallas.plane_sums(src, maps, hit, **kw)
        w = np.maximum(np.asarray(fl[1]), 1.0)
        per = [np.abs(np.asarray(a) - np.asarray(b)) / w for a, b in zip(fx[0], fl[0])]
        print("fixed - float, per sample (grey levels): max", max(float(p.max()) for p in per),
              "mean", float(np.mean([p.mean() for p in per])), "weights equal:",
              bool(jnp.array_equal(fx[1], fl[1])))
        got = _pallas.plane_sums(src, maps, hit, tile=(16, 32), masked=True, **kw)
        grouped = _pallas.plane_sums(src, maps_k, hit_k, tile=(8, 32), layers_per_program=5, **kw)
        single = _pallas.plane_sums(src, maps_k, hit_k, **kw)
        print("stack, 5 layers per program == one layer per program:",
              all(bool(jnp.array_equal(a, b)) for a, b in zip(grouped[0] + (grouped[1],), single[0] + (single[1],))))
        print("tiled masked == 1D kernel:", all(bool(jnp.array_equal(a, b)) for a, b in zip(ref[0] + (ref[1],),
                                                                                   got[0] + (got[1],))))
    if gpu:
        shifts(images, plane, view, args, add)
    dists = list(np.linspace(10.0, 40.0, args.layers))
    add(f"focal_stack {args.layers} layers (whole call)",
        lambda: po.focal_stack(rec, dists, view).image.block_until_ready(), max(3, args.repeat // 2))
    stacked = po.Plane(jnp.asarray(np.tile([0.0, 0.0, 1.0], (args.layers, 1)), jnp.float32),
                       jnp.asarray(dists, jnp.float32))
    add("  integrate(stacked planes) (whole call)", lambda: po.integrate(rec, stacked, view).image.block_until_ready())
    add("  _check_surface (stack)", lambda: _integrate._check_surface(stacked, cam))
    add("  choose_method (stack)", lambda: _integrate.choose_method(rec, stacked, cam, "auto"))
    add(f"  _integrate_core ({core}, stack)", lambda: _integrate._integrate_core(
        src, packed, s, s, cams, cam, stacked, None, 10 if gpu else 1, core).image.block_until_ready())

    print("| step | median ms | first call s |")
    print("|---|---|---|")
    for name, t, first in rows:
        print(f"| {name} | {t * 1e3:.3f} | {first:.2f} |")


def _rounds(what: str, fns: dict, repeat: int, count: int = 5) -> None:
    """Each of `fns` timed in turn, `count` rounds (host drift hits every form alike): one line, each form's time
    per round."""
    for fn in fns.values():
        fn()
    rounds = {form: [] for form in fns}
    for _ in range(count):
        for form, fn in fns.items():
            rounds[form].append(timed(fn, max(3, repeat // 2), lambda: None))
    print(f"{what} rounds (ms), " + "; ".join(
        f"{form}: " + " ".join(f"{t * 1e3:.3f}" for t in ts) for form, ts in rounds.items()), flush=True)


def shifts(images, plane, view, args, add) -> None:
    """The same images on parallel cameras (pure translations of the view): the gather-free form of the kernel
    (`shift=True`, what "auto" takes there) against the general kernel on the same data."""
    rec = geometry_recording(images, rotate_deg=0.0, z_jitter=0.0)
    s = images.shape[1]
    cam = _integrate.resolve_view(rec, view)
    assert _integrate._parallel_cameras(rec, cam) and _integrate._is_shift(rec, plane, cam)
    add("translations: integrate (whole call, auto: the shift form)",
        lambda: po.integrate(rec, plane, view).image.block_until_ready())
    add("translations: integrate (whole call, method='pallas': the general kernel)",
        lambda: po.integrate(rec, plane, view, method="pallas").image.block_until_ready())
    # The single plane's whole call with each kernel form, alternated in rounds (host drift hits both alike):
    # `integrate` itself (auto, host test included, against the general kernel), then the core alone.
    _rounds("translations: integrate", {
        "auto (shift)": lambda: po.integrate(rec, plane, view).image.block_until_ready(),
        "pallas": lambda: po.integrate(rec, plane, view, method="pallas").image.block_until_ready()}, args.repeat)
    cam_s = _integrate.resolve_view(rec, view)
    src_s, packed_s, cams_s = _integrate._device_arrays(rec)
    core = {form: (lambda form=form: _integrate._integrate_core(src_s, packed_s, s, s, cams_s, cam_s, plane, None, 10,
                                                               form).image.block_until_ready())
            for form in ("pallas", "pallas-shift")}
    _rounds("translations: _integrate_core", core, args.repeat)
    src, _, cams = _integrate._device_arrays(rec)
    nv, dv = _integrate._view_plane(plane, cam, jnp.float32)
    maps = jax.jit(lambda c, v: _kernels.plane_maps(c, v, nv, dv, jnp.float32))(cams, cam)
    hit = jax.jit(lambda v: _integrate._view_points(plane, v, jnp.float32)[1])(cam)
    kw = dict(channels=3, width=s, height=s, view_width=s, view_height=s)
    for v in [dict(), dict(shift=True), dict(shift=True, fixed=True), dict(shift=True, masked=True),
              dict(shift=True, unroll=4), dict(shift=True, unroll=1), dict(shift=True, num_warps=8),
              dict(shift=True, tile=(32, 32), num_warps=8), dict(shift=True, tile=(8, 64)),
              dict(shift=True, fixed=True, unroll=4), dict(shift=True, fixed=True, masked=True)]:
        add(f"translations: kernel {v or 'general'}", lambda v=v: jax.block_until_ready(
            _pallas.plane_sums(src, maps, hit, **v, **kw)))
    general = _pallas.plane_sums(src, maps, hit, **kw)
    fast = _pallas.plane_sums(src, maps, hit, shift=True, **kw)
    same = np.asarray(general[1]) == np.asarray(fast[1])
    diff = max(float(np.abs(np.asarray(a) - np.asarray(b))[same].max()) for a, b in zip(general[0], fast[0]))
    print(f"translations: shift kernel vs general: coverage equal at {same.mean():.6f} of the pixels, "
          f"sums within {diff:.4f} there")
    dists = list(np.linspace(10.0, 40.0, args.layers))
    add(f"translations: focal_stack {args.layers} layers (whole call, auto: the shift form)",
        lambda: po.focal_stack(rec, dists, view).image.block_until_ready(), max(3, args.repeat // 2))
    add(f"translations: focal_stack {args.layers} layers (whole call, method='pallas')",
        lambda: po.focal_stack(rec, dists, view, method="pallas").image.block_until_ready(), max(3, args.repeat // 2))


if __name__ == "__main__":
    main()
