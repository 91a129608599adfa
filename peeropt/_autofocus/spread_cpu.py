"""The layers search's tight spreads and dip votes on the CPU: numba kernels over host arrays, on every core.

What it computes is `layers.spread_planes` (the samples of every view at each sweep plane, then the tight spread
of `fraction` of the valid ones, `layers.tight_spread`) for planes given by their plane maps (`xla.plane_maps`,
as the CPU integrator's plane kernel reads them): for view pixel (u, v) and image i, `(x, y, z, front) =
M_i (u, v, 1)`; the sample counts where the view ray meets the plane in front of the view (`hit`), `front > 0`
and the image point `(x / z, y / z)` lies in the hull of pixel centres `[0, W - 1] x [0, H - 1]` (and, with
masks, where the blended alpha reaches 1/2; the value is then the alpha-weighted blend over it). Bilinear taps
are blended horizontally first, as `xla._taps` blends them.

Why: on the CPU the XLA path spends most of its time in the gathers of the bilinear taps (XLA's CPU gather is
slow) and in materialising the (views x pixels) samples before sorting them. Here one view row at a time is
sampled from every image into a small buffer (the coordinates in the CPU integrator's vectorised pass), sorted
along the image axis by a network of minima and maxima that runs across the row's pixels (vectorised; an
insertion sort per pixel was 2.5 x slower), and reduced at once, so the samples never leave the cache. On
30 x 512^2 the layers search took 1.29 s against 5.62 s with the XLA path (BENCHMARKS.md). The JAX path stays
the one on accelerators and where numba is missing.

numba is imported with this module, which the layers search imports only where it runs these kernels;
`cache=True` keeps the compiled kernels on disk for later processes.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from numba import prange

from .._integrate.cpu import _plane_coords, _taps, readonly
from .._integrate.numba_target import use_wide_vectors
from .._integrate.robust import MIN_ALPHA

use_wide_vectors()  # before the first compilation: 512-bit vectors on AVX-512 CPUs

__all__ = ["plane_spreads", "sweep_planes_np", "dip_votes_cpu", "sorting_network"]

_jit = numba.njit(parallel=True, cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
_inline = numba.njit(inline="always", error_model="numpy", fastmath={"contract"})


@functools.cache
def sorting_network(n: int) -> np.ndarray:
    """(P, 2) int32 comparators (i, j), i < j, that sort n values when applied in order (each puts the smaller
    of positions i and j at i): Batcher's odd-even merge sort (Batcher 1968) for the next power of two N >= n,
    less the comparators that touch a position >= n. They can go: padded with +inf at positions
    n .. N - 1, the full network never moves a pad (every comparator puts the larger value at the higher
    position), so the others sort the first n alone. For 30 samples 178 comparators, where the bitonic network
    of 32 this replaced (whose comparators point both ways, so none can go) had 240."""
    if n < 1:
        raise ValueError(f"a sorting network needs n >= 1, got {n}")
    size = 1
    while size < n:
        size *= 2
    pairs = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < n:
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    out = np.array(pairs, np.int32).reshape(-1, 2)
    out.flags.writeable = False
    return out


@_inline
def _row_samples(values, alpha, masked, m, hit_row, r, width, height, min_alpha, idx, fus, fvs, ms, ok, out_row):
    """Image i's samples of view row r through its plane map `m` (4, 3) into `out_row` (Wv,) and their
    validity into `ok` (Wv,): pass (1), the coordinates, is the CPU integrator's own (`_integrate.cpu`,
    vectorised, no gathers), pass (2) the taps."""
    mt = (m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1], m[2, 2], m[3, 0], m[3, 1],
          m[3, 2])
    wv = out_row.shape[0]
    _plane_coords(mt, r, 0, wv, hit_row, width, height, idx, fus, fvs, ms)
    wu = np.uint64(width)
    for c in range(wv):
        k = np.uint64(idx[c])
        fu, fv = fus[c], fvs[c]
        g00, g01, g10, g11 = _taps(values, k, wu)
        good = ms[c] > np.float32(0.0)
        if masked:
            a00, a01, a10, a11 = _taps(alpha, k, wu)
            at = a00 + fu * (a01 - a00)
            ab = a10 + fu * (a11 - a10)
            a = at + fv * (ab - at)
            good = good & (a >= min_alpha)
            g00, g01, g10, g11 = g00 * a00, g01 * a01, g10 * a10, g11 * a11
        top = g00 + fu * (g01 - g00)
        bottom = g10 + fu * (g11 - g10)
        s = top + fv * (bottom - top)
        out_row[c] = s / a if masked and good else s
        ok[c] = good


@_inline
def _tight_row(rows, count, hit_row, frac, kbuf, best, out_row):
    """Per pixel of a sorted row block `rows` (S, Wv) (invalid samples +inf at the end): the tightest window
    of k = max(3, ceil(frac x count)) samples into `out_row`, NaN where fewer than 3 are valid or the ray
    misses the plane. Vectorised across the row: one pass per distinct k in the row (usually one; a pass
    over the pixels of another k changes nothing), its windows over every start j (a window reaching into
    the +inf tail is +inf or NaN and never the least)."""
    size, wv = rows.shape
    inf = np.float32(np.inf)
    kmin, kmax = size + 1, 0
    for c in range(wv):
        n = count[c]
        k = max(3, int(np.ceil(frac * np.float32(n))))
        kbuf[c] = k
        best[c] = inf
        if n >= 3 and hit_row[c]:
            kmin = min(kmin, k)
            kmax = max(kmax, k)
    for k in range(kmin, kmax + 1):
        present = False
        for c in range(wv):
            present |= kbuf[c] == k
        if not present:
            continue
        for j in range(size - k + 1):
            top, bottom = rows[j + k - 1], rows[j]
            for c in range(wv):
                d = top[c] - bottom[c]
                best[c] = d if (kbuf[c] == k) & (d < best[c]) else best[c]
    nan = np.float32(np.nan)
    for c in range(wv):
        out_row[c] = best[c] if (count[c] >= 3) & hit_row[c] else nan


@_jit
def _spread_kernel(values, alpha, masked, maps, hit, width, height, fraction, min_alpha, n_chunks, network,
                   out):
    """Tight spreads into `out` (B, Hv, Wv) of `values` (M, H * W) float32 sampled through `maps` (B, M, 4, 3)
    float32 plane maps where `hit` (B, Hv, Wv) holds; NaN where fewer than 3 samples count. Per (plane, view
    row): every image's samples of the row (`_row_samples`; invalid ones +inf), sorted along the image axis by
    the comparators `network` (`sorting_network(M)`) as elementwise minima and maxima over the whole row
    (vectorised across the row's pixels; an insertion sort per pixel was 2.5 x slower), then per pixel the
    tightest window of max(3, ceil(fraction x count)) of its valid samples (`_tight_row`). The (row, plane)
    jobs, planes inner (neighbouring planes read nearly the same image lines, which are then still in the
    cache), are cut into contiguous chunks (`n_chunks`, a few per core), each with its own scratch buffers."""
    n_planes, m_images = maps.shape[0], maps.shape[1]
    hv, wv = hit.shape[1], hit.shape[2]
    inf = np.float32(np.inf)
    frac = np.float32(fraction)
    n_jobs = n_planes * hv
    n_chunks = max(1, min(n_jobs, n_chunks))
    for chunk in prange(n_chunks):
        rows = np.empty((m_images, wv), np.float32)
        valid = np.empty((m_images, wv), np.bool_)
        count = np.empty(wv, np.int32)
        idx = np.empty(wv, np.uint32)
        fus = np.empty(wv, np.float32)
        fvs = np.empty(wv, np.float32)
        ms = np.empty(wv, np.float32)
        kbuf = np.empty(wv, np.int32)
        best = np.empty(wv, np.float32)
        for job in range(chunk * n_jobs // n_chunks, (chunk + 1) * n_jobs // n_chunks):
            r = job // n_planes
            b = job - r * n_planes
            count[:] = 0
            for i in range(m_images):
                _row_samples(values[i], alpha[i if masked else 0], masked, maps[b, i], hit[b, r], r, width,
                             height, min_alpha, idx, fus, fvs, ms, valid[i], rows[i])
                row, ok = rows[i], valid[i]
                for c in range(wv):
                    row[c] = row[c] if ok[c] else inf
                    count[c] += np.int32(ok[c])
            for q in range(network.shape[0]):
                lo_row, hi_row = rows[network[q, 0]], rows[network[q, 1]]
                for c in range(wv):
                    x, y = lo_row[c], hi_row[c]
                    lo_row[c] = min(x, y)
                    hi_row[c] = max(x, y)
            _tight_row(rows, count, hit[b, r], frac, kbuf, best, out[b, r])


def plane_spreads(values: np.ndarray, alpha: np.ndarray | None, maps: np.ndarray, hit: np.ndarray, width: int,
                  height: int, fraction: float) -> np.ndarray:
    """(B, Hv, Wv) float32 tight spreads (the smallest range of max(3, ceil(fraction x count)) of the valid
    samples; NaN where fewer than 3 are valid) of the planes whose plane maps are `maps` (B, M, 4, 3).

    Args:
        values: (M, H * W) float32 grey images (host).
        alpha: (M, H * W) alpha in [0, 1], or None.
        maps: (B, M, 4, 3) plane maps (`xla.plane_maps_np`) of every image for each plane.
        hit: (B, Hv, Wv) bool: the view rays that meet each plane in front of the view.
        width, height: W, H of the images (>= 2).
    """
    values = np.ascontiguousarray(values, np.float32)
    masked = alpha is not None
    a = np.ascontiguousarray(alpha, np.float32) if masked else np.zeros((1, 1), np.float32)
    maps = np.ascontiguousarray(maps, np.float32)
    hit = np.ascontiguousarray(hit, np.bool_)
    out = np.empty(hit.shape, np.float32)
    if not math.isfinite(fraction) or not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    # Inputs read-only whoever made them: one compilation (see `cpu.readonly`).
    _spread_kernel(readonly(values), readonly(a), masked, readonly(maps), readonly(hit), int(width), int(height),
                   float(fraction), np.float32(MIN_ALPHA), 8 * numba.get_num_threads(),
                   readonly(sorting_network(maps.shape[1])), out)
    return out


def sweep_planes_np(cameras, view, planes, view_width: int, view_height: int) -> tuple[np.ndarray, np.ndarray]:
    """(maps (B, M, 4, 3) float32, hit (B, Hv, Wv) bool) of a batch of B planes (`Plane` with a leading batch
    axis, view or world frame) for the M batched `cameras` and the `view`, on the host in float64: the plane
    maps as `xla.plane_maps_np` makes them and where the view's rays meet each plane in front of it (as
    `Plane.intersect` decides)."""
    from .._geometry.surfaces import _EPS
    from .._integrate import xla
    from .._integrate.api import _host_camera, _host_cameras
    from .layers import view_frame_planes

    K, R, t = _host_cameras(cameras)
    Kv, Rv, cv = _host_camera(view)
    normals, offsets = view_frame_planes(planes, Rv, cv)
    us, vs = np.meshgrid(np.arange(view_width, dtype=np.float64), np.arange(view_height, dtype=np.float64))
    rays = np.stack([(us - Kv[0, 2]) / Kv[0, 0], (vs - Kv[1, 2]) / Kv[1, 1], np.ones_like(us)], -1)
    nd = np.einsum("hwk,bk->bhw", rays, normals)
    ok = np.abs(nd) > _EPS
    with np.errstate(divide="ignore", invalid="ignore"):
        hit = ok & (offsets[:, None, None] / np.where(ok, nd, 1.0) > 0.0)
    maps = np.stack([xla.plane_maps_np(K, R, t, Kv, Rv, cv, n, d) for n, d in zip(normals, offsets)])
    return maps.astype(np.float32), hit


@_jit
def _dip_kernel(spreads, k, votes):
    """Mean dip votes into `votes` (K,) of `spreads` (K, P) float32 (`layers.dip_votes`)."""
    n, p = spreads.shape
    for i in prange(n):
        total = 0.0
        if 0 < i < n - 1:
            for j in range(p):
                t = spreads[i, j]
                if not ((t <= spreads[i - 1, j]) & (t <= spreads[i + 1, j])):
                    continue  # not a local minimum (or NaN)
                near = spreads[i - k, j] if i >= k else np.float32(np.nan)
                far = spreads[i + k, j] if i + k < n else np.float32(np.nan)
                nb = np.fmin(near, far)
                rel = (np.float64(nb) - np.float64(t)) / (np.float64(nb) + 1e-3)
                if rel > 0:
                    total += rel
        votes[i] = total / p


def dip_votes_cpu(spreads: np.ndarray, k: int) -> np.ndarray:
    """`layers.dip_votes` by a numba kernel: (K,) float64 mean votes of spreads (K, ...)."""
    s = np.ascontiguousarray(np.asarray(spreads, np.float32).reshape(len(spreads), -1))
    votes = np.zeros(len(s), np.float64)
    _dip_kernel(readonly(s), int(k), votes)
    return votes
