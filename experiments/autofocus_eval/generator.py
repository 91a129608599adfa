"""Evaluation scenes for autofocus, rendered independently of peeropt's scene renderer.

    rec, truth = make_scene(seed, index, **overrides)

A scene is a textured target plane (fronto-parallel, sometimes slightly tilted) at 2-30 m behind 1-3 occluder
layers at 0.05-0.7 x its distance; each layer is a plane, or a slab of 2-3 close planes, carrying an alpha mask
of leaves, branches, a fence or blobs, textured and shaded (often with more contrast than the target). Bands:
grey (uint8), RGB (uint8; green foliage and other colours), thermal-like (smooth, low contrast, noisy; uint16
centikelvin or float32 kelvin). About a fifth of the scenes carry image-fixed content (a burnt-in date / time
stamp, a watermark, dead / hot pixels, vignetting). The knobs and their distributions are in `params.py`.

Rendering is exact geometry: every pixel is the mean of 2 x 2 sub-pixel rays; each ray is intersected with
every plane in the reference camera's frame, the plane's premultiplied colour and alpha are sampled bilinearly
(cv2.remap) and composited front to back. Occluder thresholds are chosen on the reference view's own rays so
that the requested fraction of its pixels is covered; the realised coverage is measured on the rendered alphas.

Truth (frames in `geometry.py`): distances are depths along the axis of the reference camera, image N // 2,
which is `peeropt.default_view(rec)`; `focal_px` is its focal length and `aperture` the largest distance between
two camera centres (in its image plane), the `A` of the depth-of-field criterion in `metrics.py`. `alpha`
(N, H, W) is each view's ground-truth visibility of the target (1 = seen, 0 = behind an occluder), usable as
the recording's masks for an upper bound.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from peeropt import Recording

from . import textures as tx
from .geometry import Plane, camera_offsets, max_baseline, pixel_rays, random_rotation, tilt_rotation
from .params import SceneParams, draw_params

__all__ = ["make_scene", "scene_params", "SceneParams"]

SUPERSAMPLE = 2
MIN_DETAIL_SNR = 2.0  # the camera noise is at most half the target's fine detail (standard deviations)


def scene_params(seed: int, index: int, **overrides) -> SceneParams:
    """The knobs of scene (seed, index) with `overrides` replaced (TypeError for an unknown name)."""
    p = draw_params(np.random.default_rng([int(seed), int(index), 0]))
    known = {f.name for f in dataclasses.fields(SceneParams)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(f"make_scene: unknown override(s) {unknown}; known: {sorted(known)}")
    return dataclasses.replace(p, **overrides)


# --------------------------------------------------------------------------------------------- colours


def _palette(rng, band: str, role: str) -> tuple[np.ndarray, np.ndarray]:
    """(dark, light) colours of a texture: RGB in [0, 1] (grey: their luminance), thermal: kelvin."""
    if role == "green":
        c0 = np.array([rng.uniform(0.02, 0.12), rng.uniform(0.08, 0.25), rng.uniform(0.0, 0.08)])
        c1 = np.array([rng.uniform(0.2, 0.5), rng.uniform(0.5, 0.9), rng.uniform(0.05, 0.3)])
    elif role == "other":
        c1 = rng.uniform(0.3, 1.0, 3)
        c0 = c1 * rng.uniform(0.1, 0.4)
    else:
        c0, c1 = rng.uniform(0.02, 0.35, 3), rng.uniform(0.45, 1.0, 3)
    if band == "grey":
        lum = np.array([0.299, 0.587, 0.114])
        return np.array([c0 @ lum]), np.array([c1 @ lum])
    return c0, c1


def _colourise(rng, lum, band, c0, c1, contrast, brightness, shading) -> np.ndarray:
    """(rows, cols, C) float32 colour of a luminance texture: contrast about 0.5, a linear shading gradient in
    a random direction and a brightness factor (thermal: kelvin offsets instead of factors)."""
    if band == "thermal":
        lum = cv2.GaussianBlur(lum, (0, 0), rng.uniform(1.0, 2.0))
    lp = np.clip(0.5 + contrast * (lum - 0.5), 0.0, 1.0)[..., None]
    h, w = lum.shape
    a = rng.uniform(0, 2 * math.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = (xx * math.cos(a) + yy * math.sin(a)) / max(h, w)
    ramp = (2.0 * (ramp - ramp.min()) / max(float(np.ptp(ramp)), 1e-6) - 1.0)[..., None]
    c0, c1 = (np.asarray(c, np.float32) for c in (c0, c1))
    if band == "thermal":
        return (c0 + (c1 - c0) * lp + 2.0 * shading * ramp + 2.0 * (brightness - 1.0)).astype(np.float32)
    return ((c0 + (c1 - c0) * lp) * brightness * (1.0 + shading * ramp)).astype(np.float32)


def _thermal_pair(rng, base: float, amplitude: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([base - amplitude / 2]), np.array([base + amplitude / 2])


# ------------------------------------------------------------------------------------------------ planes


def _target_plane(p: SceneParams, rng, f: float, centres, corners, thermal_base: float) -> Plane:
    plane = Plane(p0=np.array([0.0, 0.0, p.distance]), rotation=tilt_rotation(p.tilt_x, p.tilt_y))
    k = rng.uniform(0.6, 1.2)  # texel / pixel footprint at the target
    plane.fit_extent(centres, corners, k * p.distance / f)
    cell = p.target_cell_px * (p.distance / f) / plane.texel
    if p.texture == "dots":
        lum = tx.dot_texture(rng, plane.shape, max(cell, 10.0))
    else:
        lum = tx.luminance_texture(rng, p.texture, plane.shape, cell)
    if p.band == "thermal":
        c0, c1 = _thermal_pair(rng, thermal_base, rng.uniform(0.5, 3.0))
    else:
        c0, c1 = _palette(rng, p.band, "target")
    contrast = 1.0 if p.texture == "dots" else p.target_contrast
    plane.colour = _colourise(rng, lum, p.band, c0, c1, contrast, 1.0, 0.0 if p.texture == "dots" else p.shading)
    return plane


def _occluder_field(rng, kind: str, shape, size_tx: tuple[float, float], cover: float):
    """(field, per-texel luminance of the shapes or None): thresholding the field gives the mask."""
    if kind in ("leaves", "branches", "mixed"):
        field = tx.shape_field(rng, kind, shape, size_tx, cover)
        shades = rng.uniform(0.0, 1.0, size=200003).astype(np.float32)
        idx = np.minimum(field, 200002).astype(np.int64)
        return field, shades[idx]
    if kind == "fence":
        return tx.fence_field(rng, shape, 2.0 * size_tx[1]), None
    return tx.blob_field(rng, shape, size_tx[1]), None


def _layer_planes(p: SceneParams, rng, f, centres, corners, weights, thermal: tuple) -> list[dict]:
    """The occluder planes, near to far: dicts of plane, layer index, field, weight (share of -log(1 - D))."""
    out = []
    order = np.argsort(p.layer_ratios[:p.n_layers])
    for rank, li in enumerate(order):
        n_pl = int(p.layer_planes[li])
        base_ratio = float(p.layer_ratios[li])
        if p.band == "thermal":
            c0, c1 = _thermal_pair(rng, thermal[0] + rng.uniform(-6.0, 6.0), thermal[1] * p.layer_contrast[li])
        else:
            c0, c1 = _palette(rng, p.band, "green" if p.layer_green[li] else "other")
        for j in range(n_pl):
            z = p.distance * base_ratio * (1.0 + 0.04 * j)
            plane = Plane(p0=np.array([0.0, 0.0, z]), rotation=np.eye(3))
            k = rng.uniform(0.7, 1.2)
            plane.fit_extent(centres, corners, k * z / f)
            scale = (z / f) / plane.texel  # texels per view pixel at this depth
            size_tx = tuple(s * scale for s in p.layer_size_px[li])
            w = float(weights[rank]) / n_pl
            field, shade = _occluder_field(rng, p.layer_kinds[li], plane.shape, size_tx,
                                           1.0 - math.exp(-3.0 * w * -math.log(1.0 - min(p.density, 0.95))))
            lum = tx.luminance_texture(rng, p.layer_texture[li], plane.shape, max(size_tx[0] / 2, 1.5))
            if shade is not None:
                lum = 0.45 * lum + 0.55 * shade
            contrast = min(1.0, p.target_contrast * p.layer_contrast[li])
            plane.colour = _colourise(rng, lum, p.band, c0, c1, contrast, p.layer_brightness[li], p.shading)
            out.append({"plane": plane, "layer": rank, "field": field, "weight": w, "distance": z})
    return out


def _sample_nearest(plane: Plane, field: np.ndarray, rays_dot) -> np.ndarray:
    col, row = plane.texture_coords(np.zeros(3), rays_dot)
    r = np.clip(np.rint(row).astype(np.int64), 0, field.shape[0] - 1)
    c = np.clip(np.rint(col).astype(np.int64), 0, field.shape[1] - 1)
    return field[r, c].ravel()


def _fit_thresholds(occ: list[dict], rays, density: float) -> None:
    """Set each occluder plane's alpha so that the reference view's rays are covered by some plane in the
    fraction `density`: plane p covers 1 - exp(-lam w_p) of them (a quantile of its field on those rays), and
    lam is bisected on the combined coverage."""
    if not occ:
        return
    unsorted = [_sample_nearest(o["plane"], o["field"], o["plane"].dots(rays)) for o in occ]
    samples = [np.sort(s) for s in unsorted]
    m = len(samples[0])

    def thresholds(lam):
        d = [1.0 - math.exp(-lam * o["weight"]) for o in occ]
        return [s[min(int(di * m), m - 1)] if di * m < m else np.inf for s, di in zip(samples, d)]

    def cover(lam):
        hit = np.zeros(m, bool)
        for s, t in zip(unsorted, thresholds(lam)):
            hit |= s < t
        return float(hit.mean())

    lo, hi = 0.0, 8.0 * -math.log(1.0 - min(density, 0.95))
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if cover(mid) < density else (lo, mid)
    for o, t in zip(occ, thresholds(hi)):
        alpha = (o["field"] < t).astype(np.float32)
        o["plane"].alpha = alpha
        o["plane"].colour = o["plane"].colour * alpha[..., None]
        o.pop("field")


# --------------------------------------------------------------------------------------------- rendering


def _sample(plane: Plane, centre, rays_dot):
    col, row = plane.texture_coords(centre, rays_dot)
    c = cv2.remap(plane.colour, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if c.ndim == 2:
        c = c[..., None]
    a = None
    if plane.alpha is not None:
        a = cv2.remap(plane.alpha, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return c, a


def _down(x: np.ndarray, s: int) -> np.ndarray:
    h, w = x.shape[0] // s, x.shape[1] // s
    return x.reshape(h, s, w, s, *x.shape[2:]).mean(axis=(1, 3))


def _render_view(planes: list[Plane], centre, dots) -> tuple[np.ndarray, list]:
    """One view's radiance (H, W, C) and each plane's own alpha (H, W) (None for the opaque target)."""
    acc, trans, alphas = None, None, []
    for plane, d in zip(planes, dots):
        c, a = _sample(plane, centre, d)
        if acc is None:
            acc, trans = np.zeros_like(c), np.ones(c.shape[:2], np.float32)
        if a is None:
            acc += trans[..., None] * c
            alphas.append(None)
        else:
            acc += trans[..., None] * c
            trans *= 1.0 - a
            alphas.append(_down(a, SUPERSAMPLE))
    return _down(acc, SUPERSAMPLE), alphas


# --------------------------------------------------------------------------------------- camera effects


def _text_mask(shape, text: str, org, scale: float, thickness: int) -> np.ndarray:
    m = np.zeros(shape, np.uint8)  # cv2.putText draws on 8-bit images only
    cv2.putText(m, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thickness, cv2.LINE_AA)
    return m.astype(np.float32) / 255.0


def _fixed_content(p: SceneParams, rng) -> dict:
    """The image-fixed content of every view: masks and values at fixed pixels."""
    h, w = p.height, p.width
    out = {}
    if "stamp" in p.image_fixed:
        text = (f"{rng.integers(2015, 2027)}-{rng.integers(1, 13):02d}-{rng.integers(1, 29):02d} "
                f"{rng.integers(0, 24):02d}:{rng.integers(0, 60):02d}:{rng.integers(0, 60):02d}")
        scale = max(0.25, w / 640.0) * rng.uniform(0.8, 1.2)
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        x = int(rng.choice([2, max(2, w - tw - 2)]))
        y = int(rng.choice([th + 2, h - 3]))
        out["stamp"] = {"text": text, "org": (x, y), "scale": scale,
                        "fill": _text_mask((h, w), text, (x, y), scale, 1),
                        "outline": _text_mask((h, w), text, (x, y), scale, 3)}
    if "watermark" in p.image_fixed:
        scale = w / 200.0
        text = str(rng.choice(["PEER", "(c) FIELD", "DRONE", "SAMPLE"]))
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 2)
        org = (max(0, (w - tw) // 2 + int(rng.integers(-w // 8, w // 8 + 1))), (h + th) // 2)
        out["watermark"] = {"mask": _text_mask((h, w), text, org, scale, max(1, int(scale * 2))),
                            "alpha": float(rng.uniform(0.15, 0.35))}
    if "dead_pixels" in p.image_fixed:
        n = max(3, int(h * w * rng.uniform(0.0005, 0.003)))
        out["dead_pixels"] = {"rows": rng.integers(0, h, n), "cols": rng.integers(0, w, n),
                              "hot": rng.uniform(size=n) < 0.5}
    if "vignetting" in p.image_fixed:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        out["vignetting"] = {"r2": r2, "strength": float(rng.uniform(0.2, 0.5))}
    return out


def _finish_view(p: SceneParams, rng, img: np.ndarray, fixed: dict, levels: tuple[float, float],
                 noise: float) -> np.ndarray:
    """Exposure, vignetting, watermark, noise, stamp and dead pixels on one view's radiance, in place."""
    lo, hi = levels
    span = hi - lo
    if p.exposure_jitter > 0:
        g = rng.normal(0.0, p.exposure_jitter)
        img = img + g * span * 2.0 if p.band == "thermal" else img * (1.0 + g)
    if "vignetting" in fixed:
        v = fixed["vignetting"]
        if p.band == "thermal":
            img = img - (0.3 * v["strength"] * span * v["r2"])[..., None]
        else:
            img = img * (1.0 - v["strength"] * v["r2"])[..., None]
    if "watermark" in fixed:
        m = fixed["watermark"]["mask"][..., None] * fixed["watermark"]["alpha"]
        img = img * (1.0 - m) + hi * m
    img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
    if "stamp" in fixed:
        s = fixed["stamp"]
        img = img * (1.0 - s["outline"][..., None]) + lo * s["outline"][..., None]
        img = img * (1.0 - s["fill"][..., None]) + hi * s["fill"][..., None]
    if "dead_pixels" in fixed:
        d = fixed["dead_pixels"]
        img[d["rows"], d["cols"]] = np.where(d["hot"], hi, lo)[:, None]
    return img


def _store(p: SceneParams, stack: np.ndarray) -> np.ndarray:
    if p.band == "thermal":
        if p.thermal_dtype == "float32":
            return stack.astype(np.float32)
        return np.clip(np.rint(stack * 100.0), 0, 65535).astype(np.uint16)
    return np.clip(np.rint(stack * 255.0), 0, 255).astype(np.uint8)


# -------------------------------------------------------------------------------------------- the scene


def _cameras(p: SceneParams, rng):
    f = (p.width / 2.0) / math.tan(math.radians(p.fov_deg) / 2.0)
    aperture = max(p.aperture, p.min_disparity_px * p.distance / f)
    centres = camera_offsets(p.layout, p.views, aperture, rng)
    return f, centres, max_baseline(centres[:, :2])


def _weights(p: SceneParams, rng) -> np.ndarray:
    return rng.dirichlet(np.full(max(p.n_layers, 1), 2.0))[:p.n_layers]


def make_scene(seed: int, index: int, **overrides) -> tuple[Recording, dict]:
    """Scene `index` of the evaluation set `seed` (deterministic): the Recording and its truth (see the module
    docstring; `overrides` replace any field of `SceneParams`)."""
    p = scene_params(seed, index, **overrides)
    rng = np.random.default_rng([int(seed), int(index), 1])
    f, centres, aperture = _cameras(p, rng)
    rays = pixel_rays(p.width, p.height, f, SUPERSAMPLE)
    corners = rays[[0, 0, -1, -1], [0, -1, 0, -1]]
    thermal = (float(rng.uniform(275.0, 305.0)), float(rng.uniform(0.5, 3.0)))
    target = _target_plane(p, rng, f, centres, corners, thermal[0])
    occ = _layer_planes(p, rng, f, centres, corners, _weights(p, rng), thermal)
    _fit_thresholds(occ, rays, p.density)
    planes = [o["plane"] for o in occ] + [target]
    dots = [tuple(a.astype(np.float32) for a in pl.dots(rays)) for pl in planes]
    fixed = _fixed_content(p, rng)
    detail = _target_detail(target, dots[-1])
    noise = min(p.noise, detail / MIN_DETAIL_SNR)  # the target's detail stays observable through the noise
    views, ref_alphas, seen = [], None, []
    for i, c in enumerate(centres):
        img, alphas = _render_view(planes, c, dots)
        if i == p.views // 2:
            ref_alphas = alphas[:-1]
        views.append(img)
        seen.append(np.prod([1.0 - a for a in alphas[:-1]], axis=0) if len(alphas) > 1
                    else np.ones((p.height, p.width)))
    stack = np.stack(views)
    levels = (float(stack.min()), float(stack.max())) if p.band == "thermal" else (0.0, 1.0)
    if p.band == "thermal":
        levels = (levels[0] - 2.0, levels[1] + 2.0)
    stack = np.stack([_finish_view(p, rng, v, fixed, levels, noise) for v in stack])
    rec, T_world_ref = _recording(p, rng, _store(p, stack), f, centres, seed, index)
    truth = _truth(p, f, aperture, occ, ref_alphas, fixed, T_world_ref, target, seed, index)
    truth.update(noise=noise, target_detail=detail, target_detail_snr=detail / max(noise, 1e-12),
                 alpha=np.stack(seen).astype(np.float32))
    return rec, truth


def _target_detail(target: Plane, rays_dot) -> float:
    """How observable focus on the target is: the standard deviation of the unoccluded target's fine detail in
    the reference view (its luminance minus a Gaussian blur of 1.5 px), in radiance units."""
    c, _ = _sample(target, np.zeros(3), rays_dot)
    img = _down(c, SUPERSAMPLE).mean(-1).astype(np.float32)
    fine = img - cv2.GaussianBlur(img, (0, 0), 1.5)
    return float(fine[4:-4, 4:-4].std())


def _recording(p: SceneParams, rng, images, f, centres, seed, index) -> tuple[Recording, np.ndarray]:
    """The Recording with world poses `T_world_camera = T_world_ref @ (I, centre)`."""
    R = random_rotation(rng)
    t = rng.uniform(-20.0, 20.0, 3)
    n = len(centres)
    rotation = np.broadcast_to(R, (n, 3, 3)).copy()
    translation = centres @ R.T + t
    rec = Recording(images=images, rotation=rotation, translation=translation, fx=np.full(n, f), fy=np.full(n, f),
                    cx=np.full(n, (p.width - 1) / 2.0), cy=np.full(n, (p.height - 1) / 2.0),
                    names=tuple(f"view {i:02d}" for i in range(n)), source=f"autofocus_eval scene {seed}/{index}")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return rec, T


def _truth(p, f, aperture, occ, ref_alphas, fixed, T_world_ref, target: Plane, seed, index) -> dict:
    layers = []
    for rank in range(p.n_layers):
        mine = [(o, a) for o, a in zip(occ, ref_alphas) if o["layer"] == rank]
        trans = np.ones((p.height, p.width), np.float32)
        for _, a in mine:
            trans *= 1.0 - a
        l_src = int(np.argsort(p.layer_ratios[:p.n_layers])[rank])
        layers.append({"distance": float(np.mean([o["distance"] for o, _ in mine])),
                       "ratio": float(p.layer_ratios[l_src]), "plane_distances": [o["distance"] for o, _ in mine],
                       "kind": p.layer_kinds[l_src], "green": bool(p.layer_green[l_src]),
                       "size_px": list(p.layer_size_px[l_src]), "contrast": float(p.layer_contrast[l_src]),
                       "density": float(1.0 - trans.mean())})
    trans = np.ones((p.height, p.width), np.float32)
    for a in ref_alphas or []:
        trans *= 1.0 - a
    n_w = T_world_ref[:3, :3] @ target.normal
    return {
        "seed": int(seed), "index": int(index), "params": dataclasses.asdict(p),
        "distance": float(p.distance), "focal_px": float(f), "aperture": float(aperture),
        "target_disparity_px": float(f * aperture / p.distance), "view_index": p.views // 2,
        "density_requested": float(p.density) if p.n_layers else 0.0, "density": float(1.0 - trans.mean()),
        "layers": layers, "band": p.band, "texture": p.texture, "texture_kind": p.texture_kind,
        "stamp": "stamp" in fixed, "image_fixed": list(p.image_fixed),
        "stamp_text": fixed["stamp"]["text"] if "stamp" in fixed else None,
        "stamp_org": list(fixed["stamp"]["org"]) if "stamp" in fixed else None,
        "stamp_scale": float(fixed["stamp"]["scale"]) if "stamp" in fixed else None,
        "target_plane_world": {"normal": n_w.tolist(),
                               "offset": float(n_w @ (T_world_ref[:3, :3] @ target.p0 + T_world_ref[:3, 3]))},
        "T_world_ref": T_world_ref.tolist(),
    }
