"""Split-aperture agreement: a second layer detector of the layers search (`search.find_target_layer`).

Why: the consistency vote (`layers`) compares single samples, one per view, so its dip at a faint target is of
the size of the image noise (the independent scenes' weakest targets have fine detail twice the noise), and it is
not found: on the 100 tuning scenes even ground-truth occluder masks left 14 such misses. Phase-detection
autofocus asks another question: split the aperture into two halves, form each half's image and shift one
against the other until they agree. Here each half of the views (split at the median across the aperture's
longer axis, `split_views`) is integrated on every sweep plane, which averages the noise of its views away, and
the two half-integrals' fine detail (each minus its Gaussian blur of `DETAIL_SIGMA` px) is compared per window of
`WINDOW_PX` pixels by normalised cross-correlation. On a surface both halves show the same detail at the same
place; in front of or behind it the halves see it shifted against each other by the plane's disparity across
half the aperture, and the correlation drops. Occluders in front of the target are blurred in both halves, but
each half blurs them around another place, so they add little common detail; the correlation is normalised per
window, so a faint target counts as much as a bright occluder.

Per pixel, a plane votes when its correlation is a local maximum along the sweep and higher than at the planes
`layers.DIP_PX` of disparity away on both sides, by the difference; the mean vote per plane is the curve, and its
layers are found as the consistency layers are (`layers.find_layers`). Measured on the 100 tuning scenes, alone:
68 within the depth of field against 75 for the consistency layers, but 8 of its hits are misses of the
consistency layers (dense occluders in front of grey and RGB targets), so the search takes the farther of the two
choices (docs/autofocus_eval.md).

Periodic content aliases two halves: where the halves see a fence's bars (or a checkerboard) shifted against each
other by whole periods their detail agrees again, at planes that hold no surface (the demo scene's grid fence: a
layer at 17.8 m, 7.8 robust sd, behind the 4 m target). Those planes depend on the baseline between the two
groups, a surface's plane does not; so each layer of the halves must be confirmed by the outer thirds of the
views (the first and last third along the same axis: baseline 2/3 of the aperture against 1/2): a layer of their
own vote curve, at least `CONFIRM_SIGNIFICANCE` robust sd, within `CONFIRM_PLANES` planes.

A layer must also be the best plane of some pixels. Behind an opaque target the halves' correlation has small far
bumps (peeropt's own plane scene 19: 4.3 px of disparity, 10 robust sd, behind its target at 12 px), voted by pixels
whose much larger vote is on the target; counted only at each pixel's best plane (`owned_votes`) they vanish,
while a target seen through holes in the occluders is the best plane of the pixels in the holes. So a layer also
needs a layer of the owned-vote curve (`CONFIRM_SIGNIFICANCE`, `CONFIRM_PLANES`).
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from .._geometry.cameras import Camera, Intrinsics
from .._io.grey import channel_mean
from .._io.recordings import Recording
from .evaluation import scaled_view

__all__ = ["DETAIL_SIGMA", "WINDOW_PX", "SPLIT_PIXELS", "CONFIRM_SIGNIFICANCE", "CONFIRM_PLANES", "aperture_order",
           "split_views", "outer_thirds", "agreement", "pixel_votes", "agreement_votes", "owned_votes", "vote_curves",
           "confirmed", "downsampled", "split_sweep", "peak_offset"]

DETAIL_SIGMA = 1.5  # fine detail: each half-integral minus its Gaussian blur of this many pixels
WINDOW_PX = 11  # the correlation's window (pixels square)
SPLIT_PIXELS = 256 * 256  # the half-integrals are formed at most this many pixels (the images downsampled)
MIN_WEIGHT = 0.5  # pixels covered by fewer than this fraction of a half's best-covered pixel are left out
BATCH = 32  # planes integrated at a time
# A layer of the halves stands when the outer thirds' vote curve has a layer this many robust sd above its median
# within this many planes. Measured on the 100 tuning scenes (each scene's curves stored once): confirmation at
# 2, 3 or 3.7 sd within 1, 2 or 4 planes kept every layer that made a right choice (82 / 100 as without it),
# 5 sd lost one; the demo scene's alias at 19.5 px has no thirds layer within 1 plane (one of 4 sd 2 planes
# away).
CONFIRM_SIGNIFICANCE = 3.0
CONFIRM_PLANES = 1


def aperture_order(recording: Recording, view: Camera) -> np.ndarray:
    """The image indices ordered along the aperture's principal axis: the camera centres projected on the view's
    image plane (x-y of the view frame), sorted along the direction of their largest spread."""
    R = np.asarray(view.T_world_camera.rotation, np.float64)
    c = np.asarray(view.T_world_camera.translation, np.float64)
    xy = ((np.asarray(recording.translation, np.float64) - c) @ R)[:, :2]
    xy = xy - xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    return np.argsort(xy @ vt[0], kind="stable")


def split_views(recording: Recording, view: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(first, second) sorted image indices: `aperture_order` split at the median; an odd middle image goes to
    neither half."""
    order = aperture_order(recording, view)
    n = len(order)
    return np.sort(order[: n // 2]), np.sort(order[n - n // 2:])


def outer_thirds(recording: Recording, view: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) sorted image indices: the first and the last n // 3 images of `aperture_order`."""
    order = aperture_order(recording, view)
    m = len(order) // 3
    return np.sort(order[:m]), np.sort(order[len(order) - m:])


def _detail(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    d = x - cv2.GaussianBlur(x, (0, 0), DETAIL_SIGMA)
    d[~ok] = 0.0
    return d


def agreement(first: np.ndarray, second: np.ndarray, w_first: np.ndarray, w_second: np.ndarray) -> np.ndarray:
    """(K, h, w) float32: the windowed normalised cross-correlation of the fine detail of two stacks of
    half-integrals (K, h, w) (grey), NaN where either half covers a pixel less than `MIN_WEIGHT` x its best
    (`w_first`, `w_second`: the stacks' weights)."""
    out = np.full(first.shape, np.nan, np.float32)
    box = (WINDOW_PX, WINDOW_PX)
    for j in range(first.shape[0]):
        ok = (w_first[j] >= MIN_WEIGHT * max(float(w_first[j].max()), 1e-12)) & (
            w_second[j] >= MIN_WEIGHT * max(float(w_second[j].max()), 1e-12))
        if not ok.any():
            continue
        a = _detail(np.asarray(first[j], np.float32), ok)
        b = _detail(np.asarray(second[j], np.float32), ok)
        num = cv2.boxFilter(a * b, -1, box)
        den = np.sqrt(cv2.boxFilter(a * a, -1, box) * cv2.boxFilter(b * b, -1, box))
        r = num / np.maximum(den, np.float32(1e-12))
        r[~ok | (den <= 0)] = np.nan
        out[j] = r
    return out


PIXEL_CHUNK = 4096  # pixels whose votes are formed at a time (`vote_curves`): no (K, P) temporaries


def _block_votes(t: np.ndarray, k: int) -> np.ndarray:
    n = len(t)
    near = np.full_like(t, np.nan)
    far = np.full_like(t, np.nan)
    if n > k:
        near[k:] = t[:-k]
        far[:-k] = t[k:]
    with np.errstate(invalid="ignore"):
        nb = np.fmax(near, far)
        local = np.zeros_like(t, bool)
        local[1:-1] = (t[1:-1] >= t[:-2]) & (t[1:-1] >= t[2:])
        v = np.where(local & (t > nb), t - nb, np.float32(0.0))
    return np.nan_to_num(v, nan=0.0, copy=False)


def pixel_votes(ncc: np.ndarray, k: int) -> np.ndarray:
    """(K, P) float32 each pixel's vote per plane: where its correlation (K, ...) is a local maximum along the
    sweep and above the planes `k` steps away on both sides (one side at the ends), by the difference to the
    higher of those two; 0 elsewhere and where it has no correlation."""
    return _block_votes(np.asarray(ncc, np.float32).reshape(len(ncc), -1), k)


def _owned_sums(v: np.ndarray) -> np.ndarray:
    """(K,) per plane, the sum of the votes (K, P) of the pixels whose best plane it is."""
    best = np.argmax(v, axis=0)
    top = v[best, np.arange(v.shape[1])].astype(np.float64)
    return np.bincount(best, weights=top, minlength=len(v))


def owned_votes(votes: np.ndarray) -> np.ndarray:
    """(K,) the mean over pixels of each pixel's vote (`pixel_votes`, (K, P)) at its best plane only (0 at the
    others; pixels that vote nowhere count as 0)."""
    v = np.asarray(votes)
    return _owned_sums(v) / max(v.shape[1], 1)


def vote_curves(ncc: np.ndarray, k: int, *, owned: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """((K,) the mean over pixels of `pixel_votes`, (K,) `owned_votes` or None), formed `PIXEL_CHUNK` pixels at a
    time."""
    t = np.asarray(ncc, np.float32).reshape(len(ncc), -1)
    n, p = t.shape
    total = np.zeros(n)
    own = np.zeros(n) if owned else None
    for a in range(0, p, PIXEL_CHUNK):
        v = _block_votes(np.ascontiguousarray(t[:, a:a + PIXEL_CHUNK]), k)
        total += v.sum(axis=1, dtype=np.float64)
        if owned:
            own += _owned_sums(v)
    d = max(p, 1)
    return total / d, (own / d if owned else None)


def agreement_votes(ncc: np.ndarray, k: int) -> np.ndarray:
    """(K,) the mean over pixels of each plane's vote (`pixel_votes`)."""
    return vote_curves(ncc, k, owned=False)[0]


def confirmed(layers: list[int], confirm_votes: np.ndarray, margin: int,
              min_significance: float = CONFIRM_SIGNIFICANCE) -> list[int]:
    """The plane indices of `layers` that have a layer of the confirming vote curve (`find_layers` at
    `min_significance`) within `CONFIRM_PLANES` planes."""
    from .layers import find_layers

    _, ref = find_layers(confirm_votes, min_significance=min_significance, margin=margin)
    return [i for i in layers if any(abs(i - j) <= CONFIRM_PLANES for j in ref)]


def downsampled(recording: Recording, max_pixels: int) -> tuple[Recording, int]:
    """(the recording grey, as float32, downsampled by the least integer factor s leaving at most `max_pixels`
    pixels per image (INTER_AREA, intrinsics rescaled with the pixel-centre convention), s); masks kept."""
    s = max(1, math.ceil(math.sqrt(recording.width * recording.height / max_pixels)))
    w, h = max(8, recording.width // s), max(8, recording.height // s)
    grey = [channel_mean(im) for im in recording.images]
    masks = recording.masks
    if s > 1:
        grey = [cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA) for g in grey]
        if masks is not None:
            masks = np.stack([cv2.resize(np.asarray(m, np.float32), (w, h), interpolation=cv2.INTER_AREA)
                              for m in masks])
    intr = Intrinsics(recording.fx, recording.fy, recording.cx, recording.cy, recording.width,
                      recording.height).resized(w, h)
    out = dataclasses.replace(recording, images=np.stack(grey)[..., None], fx=intr.fx, fy=intr.fy, cx=intr.cx,
                              cy=intr.cy, masks=masks)
    return out, s


def split_sweep(recording: Recording, view: Camera, view_index, u: np.ndarray, aux: dict, *, kind: str,
                du_px: float, full_du_px: float, max_pixels: int = SPLIT_PIXELS, progress: bool = False):
    """The split-aperture vote curve of the halves and its layers that the outer thirds confirm (a
    `layers.LayerSweep`) of the planes at inverse distances `u` (near to far; `du_px`: one pixel of disparity at
    the evaluation resolution, `full_du_px` at the full one), seen from `view` (`view_index`: its image, or
    None). Fewer than 6 images (2 a third) give no layers."""
    from .._integrate.api import focal_stack
    from .layers import DIP_PX, STEP_PX, Layer, LayerSweep, _batch_planes, find_layers

    small, s = downsampled(recording, max_pixels)
    view_s = scaled_view(view, s)
    vw, vh = view_s.intrinsics.width, view_s.intrinsics.height
    groups = split_views(recording, view) + outer_thirds(recording, view)
    if min(len(g) for g in groups) < 2:
        return LayerSweep(u=u, votes=np.zeros(len(u)), significance=np.zeros(len(u)), layers=(), evaluations=0)
    subs = [small.subset(g.tolist()) for g in groups]
    n = len(u)
    ncc = np.empty((2, n, vh, vw), np.float32)  # the halves, the outer thirds
    chunks = range(0, n, BATCH)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc=f"split aperture {n} planes", unit="batch")
    for b in chunks:
        part = u[b:b + BATCH]
        m = len(part)
        # every batch of one shape (the last padded): one compilation on an accelerator
        planes = _batch_planes(np.concatenate([part, np.full(BATCH - m, part[-1])]), aux, kind=kind)
        st = [focal_stack(g, planes, view=view_s) for g in subs]
        for p in range(2):
            a, c = st[2 * p], st[2 * p + 1]
            ncc[p, b:b + m] = agreement(np.asarray(a.image)[:m, ..., 0], np.asarray(c.image)[:m, ..., 0],
                                        np.asarray(a.weight)[:m], np.asarray(c.weight)[:m])
    step = abs(float(u[1] - u[0])) / du_px if n > 1 else STEP_PX
    k = max(1, int(round(DIP_PX / step)))
    votes, owned = vote_curves(ncc[0], k)
    sig, idx = find_layers(votes, margin=k)
    idx = confirmed(idx, agreement_votes(ncc[1], k), k)
    idx = confirmed(idx, owned, k)
    depth = 1.0 / np.asarray(u, np.float64)
    layers = tuple(Layer(index=int(i), distance=float(depth[i]), disparity_px=float(u[i] / full_du_px),
                         vote=float(votes[i]), significance=float(sig[i])) for i in idx)
    return LayerSweep(u=u, votes=votes, significance=sig, layers=layers, evaluations=4 * n)


def peak_offset(votes: np.ndarray, i: int) -> float:
    """The sub-plane offset (-0.5 .. 0.5 planes) of the vote curve's maximum at plane `i`: the vertex of the
    parabola through it and its neighbours (0 at the ends or where the curve is not concave there)."""
    if i < 1 or i >= len(votes) - 1:
        return 0.0
    y0, y1, y2 = (float(votes[j]) for j in (i - 1, i, i + 1))
    den = y0 - 2 * y1 + y2
    return float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5)) if den < 0 else 0.0
