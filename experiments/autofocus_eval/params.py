"""The knobs of an evaluation scene (`SceneParams`) and how they are drawn from (seed, index).

Each field is one knob; `make_scene(seed, index, **overrides)` draws all of them with `draw_params` and then
replaces the overridden ones, so an override changes nothing else (the parameters and the rendering draw from
separate random streams). Per-layer knobs always hold 3 entries; the first `n_layers` are used.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .geometry import LAYOUTS
from .textures import HARD_TEXTURES, SMOOTH_TEXTURES

__all__ = ["SceneParams", "draw_params", "BANDS", "OCCLUDER_KINDS", "IMAGE_FIXED", "SIZES", "VIEW_COUNTS"]

BANDS = ("grey", "rgb", "thermal")
OCCLUDER_KINDS = ("leaves", "branches", "mixed", "fence", "blobs")
IMAGE_FIXED = ("stamp", "watermark", "dead_pixels", "vignetting")
# (width, height): a few sizes and view counts, so that the JAX programs of the method compile a few times only.
SIZES = ((96, 64), (128, 96), (160, 120), (192, 128), (256, 192), (256, 256), (320, 240), (384, 256),
         (512, 384), (512, 512))
SIZE_WEIGHTS = (3, 3, 2, 2, 2, 1.5, 1.5, 1, 1, 1)
VIEW_COUNTS = (10, 20, 30, 60)


@dataclasses.dataclass(frozen=True)
class SceneParams:
    """One scene. Lengths in metres, angles in radians unless named `_deg`; distances along the reference
    (view) camera's axis."""

    width: int = 128
    height: int = 96
    fov_deg: float = 55.0  # horizontal field of view
    views: int = 20
    layout: str = "line"  # LAYOUTS
    aperture: float = 0.2  # largest distance between two camera centres (before the disparity floor)
    min_disparity_px: float = 4.0  # the aperture is widened where the target would move less across it
    distance: float = 5.0  # target plane depth on the view axis
    tilt_x: float = 0.0  # target plane tilt (the normal about x, then y)
    tilt_y: float = 0.0
    band: str = "grey"  # BANDS
    thermal_dtype: str = "uint16"  # "uint16" (centikelvin) or "float32" (kelvin), thermal band only
    texture: str = "checker"  # target texture: HARD_TEXTURES + SMOOTH_TEXTURES (+ "dots", only by override)
    target_cell_px: float = 4.0  # target texture feature size (view pixels at the target)
    target_contrast: float = 0.7  # target luminance contrast in (0, 1]
    n_layers: int = 1  # occluder layers, 0 to 3
    density: float = 0.4  # requested fraction of the view's pixels covered by any occluder
    layer_ratios: tuple = (0.3, 0.5, 0.6)  # layer depth / target depth (sorted near to far when used)
    layer_kinds: tuple = ("leaves", "leaves", "leaves")  # OCCLUDER_KINDS
    layer_planes: tuple = (1, 1, 1)  # planes per layer (a slab of close planes when > 1)
    layer_green: tuple = (True, True, True)  # RGB: foliage green, else another colour
    layer_size_px: tuple = ((4.0, 12.0),) * 3  # (min, max) shape size, view pixels
    layer_contrast: tuple = (1.0, 1.0, 1.0)  # occluder contrast relative to the target's
    layer_brightness: tuple = (1.0, 1.0, 1.0)  # per-layer brightness factor
    layer_texture: tuple = ("noise", "noise", "noise")  # occluder surface texture kinds
    shading: float = 0.2  # shading gradient amplitude on each plane (fraction)
    exposure_jitter: float = 0.0  # per-view exposure change (relative standard deviation)
    noise: float = 0.01  # camera noise (fraction of the white level; kelvin for thermal), at most the target's
    # fine detail over generator.MIN_DETAIL_SNR
    image_fixed: tuple = ()  # IMAGE_FIXED kinds burnt into every view

    @property
    def texture_kind(self) -> str:
        return "hard" if self.texture in HARD_TEXTURES + ("dots",) else "smooth"


def _size(rng) -> tuple[int, int]:
    w = np.asarray(SIZE_WEIGHTS) / np.sum(SIZE_WEIGHTS)
    width, height = SIZES[int(rng.choice(len(SIZES), p=w))]
    if rng.uniform() < 0.2:
        width, height = height, width  # portrait
    return int(width), int(height)


def _aperture(rng, distance: float) -> float:
    """7-30 cm for targets at 2-8 m, 1-3 % of the distance beyond."""
    if distance <= 8.0:
        return float(rng.uniform(0.07, 0.30))
    return float(distance * rng.uniform(0.01, 0.03))


def _layers(rng, band: str) -> dict:
    kinds = tuple(str(k) for k in rng.choice(OCCLUDER_KINDS, size=3, p=[0.35, 0.15, 0.2, 0.15, 0.15]))
    lo = np.exp(rng.uniform(math.log(2.5), math.log(25.0), size=3))
    sizes = tuple((float(a), float(a * rng.uniform(1.5, 4.0))) for a in lo)
    return {
        "layer_ratios": tuple(float(x) for x in rng.uniform(0.05, 0.7, size=3)),
        "layer_kinds": kinds,
        "layer_planes": tuple(int(x) for x in rng.choice([1, 1, 1, 2, 3], size=3)),
        "layer_green": tuple(bool(x) for x in rng.uniform(size=3) < 0.55),
        "layer_size_px": sizes,
        "layer_contrast": tuple(float(x) for x in rng.uniform(0.6, 2.5, size=3)),
        "layer_brightness": tuple(float(x) for x in rng.uniform(0.5, 1.5, size=3)),
        "layer_texture": tuple(str(x) for x in rng.choice(HARD_TEXTURES + SMOOTH_TEXTURES, size=3)),
    }


def draw_params(rng: np.random.Generator) -> SceneParams:
    """All knobs of one scene from `rng` (the parameter stream of (seed, index))."""
    width, height = _size(rng)
    distance = float(math.exp(rng.uniform(math.log(2.0), math.log(30.0))))
    band = str(rng.choice(BANDS, p=[0.35, 0.4, 0.25]))
    tilt = rng.uniform() < 0.2
    fixed = ()
    if rng.uniform() < 0.2:
        fixed = tuple(k for k, p in zip(IMAGE_FIXED, (0.7, 0.35, 0.3, 0.3)) if rng.uniform() < p) or ("stamp",)
    texture = str(rng.choice(HARD_TEXTURES + SMOOTH_TEXTURES))
    return SceneParams(
        width=width, height=height, fov_deg=float(rng.uniform(40.0, 70.0)),
        views=int(rng.choice(VIEW_COUNTS)), layout=str(rng.choice(LAYOUTS, p=[0.4, 0.25, 0.2, 0.15])),
        aperture=_aperture(rng, distance), min_disparity_px=float(rng.uniform(4.0, 8.0)), distance=distance,
        tilt_x=float(rng.uniform(-0.2, 0.2)) if tilt else 0.0, tilt_y=float(rng.uniform(-0.2, 0.2)) if tilt else 0.0,
        band=band, thermal_dtype=str(rng.choice(["uint16", "float32"])), texture=texture,
        target_cell_px=float(rng.uniform(2.0, 10.0)), target_contrast=float(rng.uniform(0.3, 1.0)),
        n_layers=int(rng.choice([1, 2, 3], p=[0.4, 0.35, 0.25])), density=float(rng.uniform(0.1, 0.8)),
        **_layers(rng, band),
        shading=float(rng.uniform(0.0, 0.4)), exposure_jitter=float(rng.choice([0.0, 0.0, 0.03])),
        noise=float(rng.uniform(0.003, 0.02)) if band != "thermal" else float(rng.uniform(0.02, 0.12)),
        image_fixed=fixed,
    )
