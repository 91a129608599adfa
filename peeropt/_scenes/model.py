"""Procedural occluded scenes: frozen descriptions loaded from TOML, and their content as functions of position.

A scene is what lies where; `peeropt._scenes.render` images it. Everything here is host-side numpy and deterministic
for `Scene.seed`: textures and leaves are functions of world position and the seed (hashed lattices and cells),
never of the image size or the camera path, so two recordings of one scene show the same leaves.

Convention (docs/conventions.md): the world frame is the centre camera's frame (OpenCV axes: x right, y down,
z forward, metres), so depths are world z. Surface coordinates (x, y) on a fronto-parallel plane are world x
and y; on the ground plane they are world (x, z); on a duct they are (duct centre x + arc length from the
front, y) for vertical ducts. Reflectances are in [0, 1] per band (R, G, B, NIR); temperatures in Celsius.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import tomllib
import typing

import cv2
import numpy as np

from .._errors import SceneError

__all__ = [
    "Material",
    "Texture",
    "SceneObject",
    "Target",
    "Backdrop",
    "Ground",
    "Foliage",
    "Fence",
    "Sensor",
    "CameraSpec",
    "Scene",
    "load_scene",
    "scene_from_dict",
    "scene_to_dict",
    "DEFAULT_MATERIALS",
    "BANDS",
    "vdvi",
    "SceneError",
]

# Channels of the internal spectral vector: R, G, B, NIR reflectance and the normalised thermal band.
N_BANDS = 5
BANDS = {"rgb": (0, 1, 2), "rgbn": (0, 1, 2, 3), "nir": (3,), "thermal": (4,)}
PATTERNS = ("plain", "checker", "bars", "hbars", "bricks", "noise", "camo", "panels", "gravel")
OBJECT_KINDS = ("car", "bicycle", "cone", "text", "disc")
FENCE_ORIENTATIONS = ("vertical", "horizontal", "diagonal", "grid", "diamond")


def _choice(value, options, what):
    if value not in options:
        raise SceneError(f"{what} must be one of {', '.join(options)}, got {value!r}")


def _positive(value, what):
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise SceneError(f"{what} must be a positive number, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Material:
    rgbn: tuple[float, float, float, float]  # reflectance in R, G, B, near-infrared, each in [0, 1]
    temperature_c: float = 15.0  # surface temperature seen by the thermal band, degrees Celsius

    def __post_init__(self):
        if len(self.rgbn) != 4 or not all(0.0 <= float(v) <= 1.0 for v in self.rgbn):
            raise SceneError(f"material reflectance rgbn must be 4 values in [0, 1], got {self.rgbn}")


# Reflectances chosen so that VDVI = (2G - R - B) / (2G + R + B) is about 0.55 for leaves and at most about
# 0.16 for every other material (paint, metal, concrete): a vegetation index separates plants from the rest.
DEFAULT_MATERIALS: dict[str, Material] = {
    "leaf": Material((0.07, 0.22, 0.05, 0.55), 12.0),
    "leaf_dry": Material((0.20, 0.30, 0.08, 0.45), 13.0),
    "metal": Material((0.50, 0.50, 0.53, 0.45), 15.0),
    "galvanised": Material((0.62, 0.63, 0.66, 0.55), 28.0),
    "concrete": Material((0.55, 0.53, 0.50, 0.55), 16.0),
    "white": Material((0.85, 0.85, 0.85, 0.80), 15.0),
    "black": Material((0.05, 0.05, 0.05, 0.05), 15.0),
    "grey": Material((0.35, 0.35, 0.35, 0.35), 15.0),
    "paint_red": Material((0.70, 0.08, 0.07, 0.50), 30.0),
    "paint_blue": Material((0.08, 0.15, 0.60, 0.30), 30.0),
    "paint_yellow": Material((0.80, 0.62, 0.10, 0.60), 30.0),
    "orange": Material((0.90, 0.35, 0.05, 0.60), 18.0),
    "glass": Material((0.15, 0.18, 0.22, 0.10), 22.0),
    "tyre": Material((0.04, 0.04, 0.04, 0.05), 35.0),
    "asphalt": Material((0.18, 0.18, 0.19, 0.20), 18.0),
    "gravel": Material((0.45, 0.42, 0.38, 0.45), 17.0),
    "soil": Material((0.30, 0.22, 0.15, 0.35), 16.0),
    "brick": Material((0.55, 0.25, 0.18, 0.50), 16.0),
    "mortar": Material((0.70, 0.68, 0.62, 0.65), 16.0),
    "sky": Material((0.70, 0.80, 0.95, 0.60), -20.0),
    "camo_olive": Material((0.36, 0.36, 0.22, 0.40), 15.0),
    "camo_brown": Material((0.36, 0.25, 0.16, 0.35), 15.0),
    "camo_tan": Material((0.60, 0.52, 0.38, 0.55), 15.0),
    "camo_dark": Material((0.13, 0.13, 0.10, 0.15), 15.0),
}


@dataclasses.dataclass(frozen=True)
class Texture:
    pattern: str = "checker"  # plain | checker | bars | hbars | bricks | noise | camo | panels | gravel
    scale_m: float = 0.25  # period of the pattern (checker square, bar pair, brick length, noise blob), metres
    colors: tuple[str, ...] = ("concrete", "white")  # material names the pattern cycles through
    grain: float = 0.12  # amplitude of fine multiplicative brightness noise (0 = none)
    salt: int = 0  # varies the hashed pattern between surfaces of one seed (camouflage: same statistics)

    def __post_init__(self):
        _choice(self.pattern, PATTERNS, "texture pattern")
        _positive(self.scale_m, "texture scale_m")
        if not self.colors:
            raise SceneError("texture colors must name at least one material")
        if not 0.0 <= self.grain < 1.0:
            raise SceneError(f"texture grain must be in [0, 1), got {self.grain}")


@dataclasses.dataclass(frozen=True)
class SceneObject:
    kind: str  # car | bicycle | cone | text | disc: a shape painted on the target's surface
    center_m: tuple[float, float] = (0.0, 0.0)  # centre of its bounding box in surface coordinates, metres
    size_m: float = 1.0  # car / bicycle length, cone height, text block width, disc diameter, metres
    material: str = "paint_red"  # main material (car body, bicycle frame, cone, text ink, disc)

    def __post_init__(self):
        _choice(self.kind, OBJECT_KINDS, "object kind")
        _positive(self.size_m, f"{self.kind} size_m")
        if len(self.center_m) != 2:
            raise SceneError(f"object center_m must be 2 numbers, got {self.center_m}")


@dataclasses.dataclass(frozen=True)
class Target:
    kind: str = "plane"  # plane (fronto-parallel at distance_m) | ducts (a row of cylinders)
    distance_m: float = 5.0  # depth of the plane, or of the duct fronts (their points nearest the camera)
    texture: Texture = Texture()  # the surface pattern
    objects: tuple[SceneObject, ...] = ()  # shapes painted on the surface (over the pattern)
    extent_m: tuple[float, float] = (0.0, 0.0)  # (width, height) of a bounded plane; (0, 0) = unbounded
    center_m: tuple[float, float] = (0.0, 0.0)  # centre (x, y) of a bounded plane
    silhouette: str = "rectangle"  # outline of a bounded plane: rectangle | car | bicycle | cone
    duct_radius_m: float = 0.15  # ducts: cylinder radius
    duct_spacing_m: float = 0.45  # ducts: distance between neighbouring axes
    duct_count: int = 7  # ducts: how many, centred on the optical axis
    duct_axis: str = "vertical"  # ducts: vertical (along y) | horizontal (along x)

    def __post_init__(self):
        _choice(self.kind, ("plane", "ducts"), "target kind")
        _positive(self.distance_m, "target distance_m")
        _choice(self.silhouette, ("rectangle", "car", "bicycle", "cone"), "target silhouette")
        if len(self.extent_m) != 2 or min(self.extent_m) < 0:
            raise SceneError(f"target extent_m must be two non-negative numbers, got {self.extent_m}")
        if self.kind == "ducts":
            _positive(self.duct_radius_m, "duct_radius_m")
            if self.duct_spacing_m < 2 * self.duct_radius_m:
                raise SceneError(f"duct_spacing_m {self.duct_spacing_m} is less than the duct diameter")
            if int(self.duct_count) < 1:
                raise SceneError(f"duct_count must be at least 1, got {self.duct_count}")
            _choice(self.duct_axis, ("vertical", "horizontal"), "duct_axis")

    @property
    def bounded(self) -> bool:
        return self.kind == "plane" and min(self.extent_m) > 0


@dataclasses.dataclass(frozen=True)
class Backdrop:
    distance_m: float = 10.0  # depth of a fronto-parallel plane behind the target (a wall, a hedge, a field)
    texture: Texture = Texture("noise", 0.5, ("concrete", "grey"))  # its pattern

    def __post_init__(self):
        _positive(self.distance_m, "backdrop distance_m")


@dataclasses.dataclass(frozen=True)
class Ground:
    height_m: float = 1.5  # camera height above the ground: the ground is the world plane y = +height_m
    texture: Texture = Texture("gravel", 0.2, ("gravel", "soil"))  # its pattern in (x, z)

    def __post_init__(self):
        _positive(self.height_m, "ground height_m")


@dataclasses.dataclass(frozen=True)
class Foliage:
    density: float = 0.5  # fraction of the target hidden from the centre view by all occluders (fence included)
    near_m: float = 1.0  # depth of the nearest leaf layer
    far_m: float = 2.0  # depth of the farthest leaf layer
    layers: int = 4  # thin leaf layers spread evenly over [near_m, far_m]
    leaf_length_m: float = 0.08  # median leaf length (tip to tip)
    leaf_sigma: float = 0.35  # log-normal spread of leaf lengths (natural log units)
    leaf_aspect: float = 0.45  # leaf width / length
    material: str = "leaf"  # base leaf material; every leaf varies its brightness and hue
    brightness_jitter: float = 0.35  # leaf brightness factors are uniform in [1 - j, 1 + j]
    hue_jitter: float = 0.12  # green reflectance factors are uniform in [1 - h, 1 + h]

    def __post_init__(self):
        if not 0.0 <= self.density <= 0.97:
            raise SceneError(f"foliage density must be in [0, 0.97], got {self.density}")
        _positive(self.near_m, "foliage near_m")
        if self.far_m < self.near_m:
            raise SceneError(f"foliage far_m {self.far_m} is nearer than near_m {self.near_m}")
        if int(self.layers) < 1:
            raise SceneError(f"foliage layers must be at least 1, got {self.layers}")
        _positive(self.leaf_length_m, "leaf_length_m")
        if not 0.05 <= self.leaf_aspect <= 1.0:
            raise SceneError(f"leaf_aspect must be in [0.05, 1], got {self.leaf_aspect}")
        if not 0.0 <= self.brightness_jitter < 1.0 or not 0.0 <= self.hue_jitter < 1.0:
            raise SceneError("brightness_jitter and hue_jitter must be in [0, 1)")

    @property
    def depths_m(self) -> tuple[float, ...]:
        k = int(self.layers)
        if k == 1:
            return (0.5 * (self.near_m + self.far_m),)
        return tuple(float(z) for z in np.linspace(self.near_m, self.far_m, k))


@dataclasses.dataclass(frozen=True)
class Fence:
    distance_m: float = 1.5  # depth of the fence plane
    orientation: str = "vertical"  # vertical | horizontal | diagonal (angle_deg) | grid | diamond (+-angle_deg)
    bar_width_m: float = 0.012  # width of a bar
    spacing_m: float = 0.10  # distance between neighbouring bars (centre to centre)
    angle_deg: float = 45.0  # diagonal / diamond: bar direction measured from vertical
    offset_m: float = 0.0  # shifts the bar pattern across the bars
    material: str = "metal"  # bar material (round bars are shaded across their width)

    def __post_init__(self):
        _positive(self.distance_m, "fence distance_m")
        _choice(self.orientation, FENCE_ORIENTATIONS, "fence orientation")
        _positive(self.bar_width_m, "fence bar_width_m")
        if self.spacing_m <= self.bar_width_m:
            raise SceneError(f"fence spacing_m {self.spacing_m} must exceed bar_width_m {self.bar_width_m}")

    @property
    def normal_angles_rad(self) -> tuple[float, ...]:
        """Directions (in the x-y plane, from +x) across each family of bars."""
        a = math.radians(self.angle_deg)
        return {
            "vertical": (0.0,),
            "horizontal": (math.pi / 2,),
            "diagonal": (a,),
            "grid": (0.0, math.pi / 2),
            "diamond": (a, -a),
        }[self.orientation]


@dataclasses.dataclass(frozen=True)
class Sensor:
    exposure: float = 1.0  # gain from reflectance to the pixel's full scale (1 = reflectance 1 saturates)
    noise_std: float = 0.0  # standard deviation of additive noise, as a fraction of full scale
    dtype: str = "uint8"  # stored pixel type: uint8 | uint16 | float32 (float: exposed values, unclipped)
    thermal_range_c: tuple[float, float] = (0.0, 40.0)  # temperatures mapped to 0 and full scale (thermal band)

    def __post_init__(self):
        _positive(self.exposure, "sensor exposure")
        if self.noise_std < 0:
            raise SceneError(f"sensor noise_std must be non-negative, got {self.noise_std}")
        _choice(self.dtype, ("uint8", "uint16", "float32"), "sensor dtype")
        lo, hi = self.thermal_range_c
        if not hi > lo:
            raise SceneError(f"sensor thermal_range_c must be increasing, got {self.thermal_range_c}")

    @property
    def full_scale(self) -> float:
        return {"uint8": 255.0, "uint16": 65535.0, "float32": 1.0}[self.dtype]


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    fov_deg: float = 50.0  # horizontal field of view (square pixels, principal point at the image centre)
    width: int = 512  # image width in pixels
    height: int = 384  # image height in pixels

    def __post_init__(self):
        if not 0.0 < self.fov_deg < 170.0:
            raise SceneError(f"camera fov_deg must be in (0, 170), got {self.fov_deg}")
        if int(self.width) < 2 or int(self.height) < 2:
            raise SceneError(f"camera size must be at least 2 x 2, got {self.width} x {self.height}")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A procedural occluded scene. The centre camera sits at the world origin looking along +z."""

    name: str = "scene"  # label written into recordings
    seed: int = 0  # every hashed pattern and leaf derives from it
    bands: str = "rgb"  # rendered channels: rgb | rgbn (RGB + near-infrared) | nir | thermal
    camera: CameraSpec = CameraSpec()  # default camera of recordings (the CLI may override size and fov)
    target: Target = Target()  # what the peering should reveal
    backdrop: Backdrop | None = None  # a plane behind the target (required behind ducts and bounded targets)
    ground: Ground | None = None  # a ground plane below the camera
    foliage: Foliage | None = None  # leaf layers between camera and target
    fence: Fence | None = None  # a bar fence between camera and target
    sensor: Sensor = Sensor()  # exposure, noise and pixel type
    sky: str = "sky"  # material seen by rays that hit nothing
    materials: tuple[tuple[str, Material], ...] = ()  # additions to / overrides of DEFAULT_MATERIALS

    def __post_init__(self):
        _choice(self.bands, tuple(BANDS), "scene bands")
        d = self.target.distance_m
        occluders = (("foliage far_m", self.foliage and self.foliage.far_m),
                     ("fence distance_m", self.fence and self.fence.distance_m))
        for what, occ in occluders:
            if occ and occ >= d:
                raise SceneError(f"{what} {occ} must be nearer than the target ({d} m)")
        nearest_back = d + (2 * self.target.duct_radius_m if self.target.kind == "ducts" else 0.0)
        if self.backdrop is not None and self.backdrop.distance_m <= nearest_back:
            raise SceneError(f"backdrop distance_m {self.backdrop.distance_m} must lie behind the target")
        mats = self.material_table
        used = [self.sky, *self.target.texture.colors, *(o.material for o in self.target.objects)]
        if self.backdrop:
            used += self.backdrop.texture.colors
        if self.ground:
            used += self.ground.texture.colors
        if self.foliage:
            used.append(self.foliage.material)
        if self.fence:
            used.append(self.fence.material)
        missing = sorted({m for m in used if m not in mats})
        if missing:
            raise SceneError(f"scene '{self.name}': unknown materials {missing}; define them under [materials]")

    @property
    def material_table(self) -> dict[str, Material]:
        return {**DEFAULT_MATERIALS, **dict(self.materials)}

    @property
    def target_distance_m(self) -> float:
        return float(self.target.distance_m)

    @property
    def channels(self) -> tuple[int, ...]:
        return BANDS[self.bands]

    def to_dict(self) -> dict:
        """`scene_to_dict(self)`: nested tables, as a scene TOML holds them."""
        return scene_to_dict(self)

    @staticmethod
    def from_dict(doc: dict) -> Scene:
        """`scene_from_dict(doc)`: a scene from nested tables (unknown keys are errors)."""
        return scene_from_dict(doc)

    def replace(self, **changes) -> Scene:
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------------------- TOML <-> Scene


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene from a TOML file (see configs/scenes/), or one of the scenes peeropt carries by its name
    (`load_scene("fence_foliage")`). The file must have a [target] table (a file without one, or an empty
    file, is refused rather than given the default target)."""
    from .._io.resources import resolve_config

    path = resolve_config("scenes", path)
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SceneError(f"{path}: not a readable TOML scene ({exc})") from exc
    if not isinstance(doc.get("target"), dict):
        what = "is empty" if not doc else "has no [target] table"
        raise SceneError(f"{path}: the scene {what}; a scene needs a [target] table (at least distance_m, in m)")
    if "distance_m" not in doc["target"]:
        raise SceneError(f"{path}: [target] has no distance_m (the target's depth in metres, > 0)")
    try:
        scene = scene_from_dict(doc)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None
    if "name" not in doc:
        scene = scene.replace(name=path.stem)
    return scene


def scene_from_dict(doc: dict) -> Scene:
    """Build a scene from nested tables (a parsed TOML document); unknown keys are errors."""
    doc = dict(doc)
    mats = doc.pop("materials", {}) or {}
    if not isinstance(mats, dict):
        raise SceneError("[materials] must be a table of tables")
    materials = tuple((str(k), _build(Material, v, f"materials.{k}")) for k, v in sorted(mats.items()))
    scene = _build(Scene, doc, "scene")
    return dataclasses.replace(scene, materials=materials) if materials else scene


def scene_to_dict(scene: Scene) -> dict:
    """A TOML/JSON-ready description (absent parts omitted; `scene_from_dict` inverts it)."""

    def conv(x):
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)
                    if getattr(x, f.name) is not None and f.name != "materials"}
        if isinstance(x, tuple):
            return [conv(v) for v in x]
        return x

    out = conv(scene)
    if scene.materials:
        out["materials"] = {k: conv(m) for k, m in scene.materials}
    return out


def _build(cls, table, where: str):
    if not isinstance(table, dict):
        raise SceneError(f"[{where}] must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise SceneError(f"[{where}]: unknown keys {unknown} (known: {sorted(names)})")
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in table.items()}
    try:
        return cls(**kwargs)
    except SceneError as exc:
        raise SceneError(f"[{where}]: {exc}") from None
    except TypeError as exc:
        raise SceneError(f"[{where}]: {exc}") from None


def _convert(hint, value, where: str):
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        inner = [a for a in args if a is not type(None)][0]
        return _convert(inner, value, where)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise SceneError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise SceneError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise SceneError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if hint is str:
        if not isinstance(value, str):
            raise SceneError(f"{where}: expected a string, got {value!r}")
        return value
    return value


# --------------------------------------------------------------------------------------- spectral values


def spectrum(material: Material, sensor: Sensor) -> np.ndarray:
    """The (5,) internal vector of a material: R, G, B, NIR reflectance and the normalised thermal band."""
    lo, hi = sensor.thermal_range_c
    return np.array([*material.rgbn, (material.temperature_c - lo) / (hi - lo)], np.float32)


def vdvi(image: np.ndarray) -> np.ndarray:
    """`peeropt._io.masks.vdvi` of an (..., 3+) RGB image as a numpy array: (2G - R - B) / (2G + R + B) in
    [-1, 1], 0 where there is no signal (2G + R + B = 0)."""
    from .._io.masks import vdvi as vdvi_of

    return np.asarray(vdvi_of(image))


# ----------------------------------------------------------------------------- hashing and value noise

_M1, _M2 = np.uint32(0x7FEB352D), np.uint32(0x846CA68B)


def hash_u32(*keys) -> np.ndarray:
    """A well-mixed uint32 hash of integer arrays (broadcast together); wraps modulo 2**32."""
    h = np.uint32(0x9E3779B9)
    for k in keys:
        k = np.asarray(k).astype(np.int64).astype(np.uint32)
        h = _mix(h ^ (k + np.uint32(0x632BE5AB)))
    return h


def _mix(x):
    x = np.asarray(x, np.uint32)
    x = x ^ (x >> np.uint32(16))
    x = x * _M1
    x = x ^ (x >> np.uint32(15))
    x = x * _M2
    return x ^ (x >> np.uint32(16))


def _unit(h) -> np.ndarray:
    """uint32 -> float64 uniform in [0, 1)."""
    return (np.asarray(h, np.uint32) >> np.uint32(8)).astype(np.float64) / float(1 << 24)


def value_noise(xs: np.ndarray, ys: np.ndarray, scale_m: float, *keys) -> np.ndarray:
    """Smooth noise in [0, 1] on the grid xs (W,) x ys (H,) metres: a hashed lattice of spacing `scale_m`,
    interpolated bicubically. Lattice values depend only on position and `keys`, not on the grid."""
    gx, gy = xs / scale_m, ys / scale_m
    ix0, iy0 = int(math.floor(gx.min())) - 2, int(math.floor(gy.min())) - 2
    ix1, iy1 = int(math.ceil(gx.max())) + 3, int(math.ceil(gy.max())) + 3
    lat_x, lat_y = np.arange(ix0, ix1), np.arange(iy0, iy1)
    lattice = _unit(hash_u32(lat_x[None, :], lat_y[:, None], *keys)).astype(np.float32)
    mx = np.broadcast_to((gx - ix0).astype(np.float32)[None, :], (len(ys), len(xs)))
    my = np.broadcast_to((gy - iy0).astype(np.float32)[:, None], (len(ys), len(xs)))
    out = cv2.remap(lattice, np.ascontiguousarray(mx), np.ascontiguousarray(my), cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out, 0.0, 1.0)


def fbm(xs, ys, scale_m, octaves, *keys) -> np.ndarray:
    """Fractal sum of `octaves` value noises (halving scale, halving amplitude), normalised to about [0, 1]."""
    total, norm = np.zeros((len(ys), len(xs)), np.float32), 0.0
    for o in range(octaves):
        amp = 0.5**o
        total += amp * value_noise(xs, ys, scale_m * 0.5**o, *keys, o)
        norm += amp
    return total / norm


# ------------------------------------------------------------------------------------- surface textures


def texture_image(texture: Texture, objects: tuple[SceneObject, ...], xs: np.ndarray, ys: np.ndarray,
                  scene: Scene, surface_key: int) -> np.ndarray:
    """The (H, W, 5) spectral values of a surface sampled on the grid xs (W,) x ys (H,) metres."""
    mats, sensor = scene.material_table, scene.sensor
    cols = np.stack([spectrum(mats[c], sensor) for c in texture.colors])  # (K, 5)
    keys = (scene.seed, surface_key, texture.salt)
    s = texture.scale_m
    X, Y = np.meshgrid(xs, ys)
    k = len(cols)
    p = texture.pattern
    if p == "plain":
        out = np.broadcast_to(cols[0], X.shape + (N_BANDS,)).copy()
    elif p == "checker":
        idx = (np.floor(X / s).astype(np.int64) + np.floor(Y / s).astype(np.int64)) % k
        out = cols[idx]
    elif p in ("bars", "hbars"):
        q = X if p == "bars" else Y
        out = cols[np.floor(2 * q / s).astype(np.int64) % k]
    elif p == "bricks":
        bh = s / 3.0
        row = np.floor(Y / bh).astype(np.int64)
        xr = X / s + 0.5 * (row % 2)
        col = np.floor(xr).astype(np.int64)
        mortar = ((xr - col) * s < 0.012) | ((Y / bh - row) * bh < 0.012)
        shade = 0.8 + 0.4 * _unit(hash_u32(col, row, *keys))[..., None]
        out = np.where(mortar[..., None], cols[min(1, k - 1)], cols[0] * shade)
    elif p in ("noise", "gravel"):
        t = fbm(xs, ys, s, 3 if p == "noise" else 4, *keys)[..., None]
        t = np.clip((t - 0.5) * 2.2 + 0.5, 0, 1)
        out = cols[0] * (1 - t) + cols[min(1, k - 1)] * t
    elif p == "camo":
        t = fbm(xs, ys, s, 3, *keys)
        # Thresholds at the quantiles of 3-octave value noise (about normal, mean 0.5, sd 0.16): equal areas.
        edges = np.array([0.5 + 0.16 * statistics.NormalDist().inv_cdf(i / k) for i in range(1, k)])
        out = cols[np.searchsorted(edges, t)]
    elif p == "panels":
        u = X / s
        v = Y / (2 * s)
        seam = (np.abs(u - np.round(u)) * s < 0.01) | (np.abs(v - np.round(v)) * 2 * s < 0.01)
        shade = 0.85 + 0.3 * _unit(hash_u32(np.floor(u), np.floor(v), *keys))[..., None]
        out = np.where(seam[..., None], cols[min(1, k - 1)], cols[0] * shade)
    else:  # pragma: no cover - validated in Texture
        raise SceneError(p)
    out = np.asarray(out, np.float32)
    if texture.grain > 0:
        grain = value_noise(xs, ys, max(s / 10.0, 0.004), *keys, 77)
        factor = 1.0 + texture.grain * (2.0 * grain - 1.0)
        out[..., :4] *= factor[..., None]
    if objects:
        colour, alpha = draw_objects(objects, xs, ys, scene, surface_key)
        out = np.where(alpha[..., None] > 0, colour, out)
    out[..., :4] = np.clip(out[..., :4], 0.0, 1.0)
    return out


def object_parts(obj: SceneObject, seed: int = 0, index: int = 0) -> list[tuple[list[np.ndarray], str]]:
    """The shape of an object as [(polygons (each (V, 2) metres, even-odd filled), material)], painted in order.

    Polygons are in surface coordinates (x right, y down) with the bounding box centred on `center_m`.
    """
    L = obj.size_m
    main = obj.material
    parts: list[tuple[list[np.ndarray], str]] = []
    if obj.kind == "car":
        body = [(-0.5, 0.03), (-0.5, -0.09), (-0.44, -0.14), (-0.26, -0.16), (-0.16, -0.29), (0.10, -0.29),
                (0.22, -0.16), (0.45, -0.13), (0.5, -0.07), (0.5, 0.03)]
        parts.append(([np.array(body)], main))
        parts.append(([np.array([(-0.14, -0.265), (-0.025, -0.265), (-0.025, -0.17), (-0.23, -0.17)]),
                       np.array([(0.005, -0.265), (0.09, -0.265), (0.19, -0.17), (0.005, -0.17)])], "glass"))
        parts.append(([np.array([(0.465, -0.11), (0.5, -0.11), (0.5, -0.08), (0.465, -0.08)])], "white"))
        for cx in (-0.3, 0.3):
            parts.append(([_circle(cx, 0.03, 0.085)], "tyre"))
            parts.append(([_circle(cx, 0.03, 0.045)], "metal"))
    elif obj.kind == "bicycle":
        for cx in (-0.32, 0.32):
            parts.append(([_circle(cx, 0.0, 0.2), _circle(cx, 0.0, 0.175)], "tyre"))
        rear, bb, seat, head, front = (-0.32, 0.0), (-0.02, 0.02), (-0.1, -0.3), (0.2, -0.3), (0.32, 0.0)
        tubes = [(rear, bb), (rear, seat), (seat, bb), (seat, head), (bb, head), (head, front),
                 (head, (0.16, -0.42)), ((0.12, -0.42), (0.22, -0.42))]
        parts.append(([_segment(a, b, 0.028) for a, b in tubes], main))
        parts.append(([np.array([(-0.17, -0.33), (-0.04, -0.33), (-0.04, -0.3), (-0.17, -0.3)])], "black"))
    elif obj.kind == "cone":
        half = lambda v: 0.05 + 0.17 * (v + 0.5) / 0.95
        parts.append(([np.array([(-half(0.45), 0.45), (half(0.45), 0.45), (0.05, -0.5), (-0.05, -0.5)])], main))
        for v0, v1 in ((-0.12, 0.02), (0.15, 0.28)):
            parts.append(([np.array([(-half(v0), v0), (half(v0), v0), (half(v1), v1), (-half(v1), v1)])],
                          "white"))
        parts.append(([np.array([(-0.32, 0.44), (0.32, 0.44), (0.32, 0.5), (-0.32, 0.5)])], "black"))
    elif obj.kind == "text":
        rng = np.random.default_rng([seed, index, 7])
        polys = []
        for line in range(3):
            top = -0.2 + line * 0.15
            x = -0.5
            while True:
                word = rng.integers(2, 8)
                if x + word * 0.045 > 0.5:
                    break
                for _ in range(word):
                    tall = rng.random()
                    y0 = top - (0.03 if tall < 0.25 else 0.0)
                    y1 = top + 0.08 + (0.03 if 0.25 <= tall < 0.35 else 0.0)
                    w = 0.012 if rng.random() < 0.5 else 0.03
                    polys.append(np.array([(x, y0), (x + w, y0), (x + w, y1), (x, y1)]))
                    x += w + 0.015
                x += 0.04
        parts.append((polys, main))
    elif obj.kind == "disc":
        parts.append(([_circle(0.0, 0.0, 0.5)], main))
    allv = np.concatenate([p for polys, _ in parts for p in polys])
    centre = 0.5 * (allv.min(0) + allv.max(0))
    offset = np.asarray(obj.center_m, np.float64)
    return [([(np.asarray(p, np.float64) - centre) * L + offset for p in polys], m) for polys, m in parts]


def _circle(cx, cy, r, n=64):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)


def _segment(a, b, width):
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    n = np.array([-d[1], d[0]]) / (np.linalg.norm(d) + 1e-12) * (width / 2)
    return np.array([a + n, b + n, b - n, a - n])


_SHIFT = 4  # sub-pixel bits for cv2 polygon filling


def _fixed_point(p, xs, ys) -> np.ndarray:
    """Vertices (..., 2) in metres as cv2's fixed-point pixel coordinates (int32) on the grid xs (W,) x ys (H,)."""
    dx, dy = xs[1] - xs[0] if len(xs) > 1 else 1.0, ys[1] - ys[0] if len(ys) > 1 else 1.0
    return np.round(((p - (xs[0], ys[0])) / (dx, dy)) * (1 << _SHIFT)).astype(np.int32)


def _raster(polys, xs, ys, value=1, image=None, dtype=np.uint8):
    """Fill polygons (metres) into an image on the regular grid xs (W,) x ys (H,) (texel centres)."""
    if image is None:
        image = np.zeros((len(ys), len(xs)), dtype)
    cv2.fillPoly(image, [_fixed_point(p, xs, ys) for p in polys], value, lineType=cv2.LINE_8, shift=_SHIFT)
    return image


def paint_ranked(polys: np.ndarray, xs, ys, image: np.ndarray, first: int = 0) -> np.ndarray:
    """Fill polygon k of `polys` (B, V, 2) (metres) with the value `first + k` into `image` on the grid xs x ys,
    from the last to the first, so that each texel ends up with the lowest value whose polygon covers it
    (`_raster` of one polygon at a time in that order; the vertices converted for all polygons at once)."""
    pts = _fixed_point(polys, xs, ys)
    for k in range(len(pts) - 1, -1, -1):
        cv2.fillPoly(image, [pts[k]], first + k, lineType=cv2.LINE_8, shift=_SHIFT)
    return image


def draw_objects(objects, xs, ys, scene: Scene, surface_key: int) -> tuple[np.ndarray, np.ndarray]:
    """Spectral values (H, W, 5) and coverage (H, W) uint8 of the objects painted on a surface."""
    mats, sensor = scene.material_table, scene.sensor
    colour = np.zeros((len(ys), len(xs), N_BANDS), np.float32)
    alpha = np.zeros((len(ys), len(xs)), np.uint8)
    for i, obj in enumerate(objects):
        for polys, mat in object_parts(obj, scene.seed, i):
            m = _raster(polys, xs, ys)
            colour[m > 0] = spectrum(mats[mat], sensor)
            alpha |= m
    return colour, alpha


def silhouette_mask(target: Target, xs, ys) -> np.ndarray:
    """Coverage (H, W) uint8 of a bounded target plane on the grid."""
    w, h = target.extent_m
    cx, cy = target.center_m
    if target.silhouette == "rectangle":
        poly = np.array([(cx - w / 2, cy - h / 2), (cx + w / 2, cy - h / 2), (cx + w / 2, cy + h / 2),
                         (cx - w / 2, cy + h / 2)])
        return _raster([poly], xs, ys)
    obj = SceneObject(target.silhouette, (cx, cy), 1.0, "black")
    parts = object_parts(obj)
    allv = np.concatenate([p for polys, _ in parts for p in polys])
    span = allv.max(0) - allv.min(0)
    scale = min(w / span[0], h / span[1])
    m = np.zeros((len(ys), len(xs)), np.uint8)
    for polys, _ in object_parts(dataclasses.replace(obj, size_m=scale)):
        # The silhouette is the union of the parts' outer outlines (a bicycle's wheel rings stay rings).
        m |= _raster(polys, xs, ys)
    return m


# ------------------------------------------------------------------------------------------------ leaves


def leaf_capacity(foliage: Foliage) -> int:
    """Leaf candidates per cell (of side leaf_length_m) per layer, enough to hide 95 % of the target.

    Every candidate has a presence value u0; the renderer keeps those with u0 < p and calibrates p to the
    requested density, so a fixed capacity makes scenes of one seed nested in density (denser = more leaves).
    """
    k = int(foliage.layers)
    d_cap = max(0.95, foliage.density + 0.02)
    per_layer = 1.0 - (1.0 - d_cap) ** (1.0 / k)
    mean_area = (2.0 / 3.0) * foliage.leaf_aspect * foliage.leaf_length_m**2 * math.exp(2 * foliage.leaf_sigma**2)
    # Overlapping leaves: coverage 1 - exp(-lambda A); 1.5x margin so the calibrated p stays below 1.
    lam = -math.log(1.0 - per_layer) / mean_area * 1.5
    return max(1, int(math.ceil(lam * foliage.leaf_length_m**2)))


def leaf_candidates(foliage: Foliage, seed: int, layer: int, x_range, y_range) -> dict[str, np.ndarray]:
    """All leaf candidates of one layer whose cells touch the rectangle x_range x y_range (metres).

    Returns arrays of equal length B: centre (B, 2), length (B,), angle (B,), u0 (B,) presence values,
    brightness (B,), hue (B,). Each candidate depends only on its cell, slot, layer and the seed.
    """
    c = foliage.leaf_length_m
    m = leaf_capacity(foliage)
    reach = 3.0 * c  # the longest leaf (clipped below) reaches at most this far from its cell
    i = np.arange(math.floor((x_range[0] - reach) / c), math.ceil((x_range[1] + reach) / c) + 1)
    j = np.arange(math.floor((y_range[0] - reach) / c), math.ceil((y_range[1] + reach) / c) + 1)
    ci, cj, slot = (a.ravel() for a in np.meshgrid(i, j, np.arange(m), indexing="ij"))
    h = [hash_u32(ci, cj, slot, layer, seed, 1000 + q) for q in range(7)]
    u = [_unit(x) for x in h]
    z = math.sqrt(2.0) * _erfinv(2.0 * np.clip(u[3], 1e-6, 1 - 1e-6) - 1.0)
    length = c * np.exp(foliage.leaf_sigma * np.clip(z, -2.5, 2.5))
    length = np.clip(length, 0.3 * c, 2.0 * c)
    return {
        "center": np.stack([(ci + u[1]) * c, (cj + u[2]) * c], axis=1),
        "length": length,
        "angle": u[4] * np.pi,
        "u0": u[0].astype(np.float32),
        "brightness": (1.0 - foliage.brightness_jitter + 2 * foliage.brightness_jitter * u[5]),
        "hue": (1.0 - foliage.hue_jitter + 2 * foliage.hue_jitter * u[6]),
    }


def leaf_polygons(center, length, angle, aspect, n=16) -> np.ndarray:
    """Pointed leaf outlines (B, 2n, 2) of B leaves (centre (B, 2), length L (B,), angle (B,)): half-width
    aspect * L * (1 - s^2) / 2 along s in [-1, 1] of the midrib (float64, the cosines and sines by `math`)."""
    s = np.linspace(-1.0, 1.0, n)
    half = 0.5 * np.asarray(length, np.float64)
    w = (aspect * half)[:, None] * (1.0 - s**2)
    ca = np.array([math.cos(a) for a in np.asarray(angle, np.float64)])[:, None]
    sa = np.array([math.sin(a) for a in np.asarray(angle, np.float64)])[:, None]
    xs = np.concatenate([s, s[::-1]])[None, :] * half[:, None]
    ys = np.concatenate([w, -w[:, ::-1]], axis=1)
    center = np.asarray(center, np.float64)
    return np.stack([center[:, :1] + ca * xs - sa * ys, center[:, 1:] + sa * xs + ca * ys], axis=2)


def leaf_spectra(foliage: Foliage, cand: dict, scene: Scene) -> np.ndarray:
    """(B, 5) spectral values of leaf candidates: brightness on every reflectance, hue on green and NIR."""
    base = spectrum(scene.material_table[foliage.material], scene.sensor)
    out = np.broadcast_to(base, (len(cand["u0"]), N_BANDS)).copy()
    out[:, :4] *= cand["brightness"][:, None]
    out[:, 1] *= cand["hue"]
    out[:, 3] *= cand["hue"]
    out[:, :4] = np.clip(out[:, :4], 0, 1)
    return out.astype(np.float32)


def _erfinv(y):
    """Inverse error function (Giles' single-precision approximation), for log-normal leaf lengths."""
    y = np.asarray(y, np.float64)
    w = -np.log((1.0 - y) * (1.0 + y))
    small = w < 5.0
    ws = w - 2.5
    p1 = 2.81022636e-08
    for c in (3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087, -0.00125372503, -0.00417768164,
              0.246640727, 1.50140941):
        p1 = c + p1 * ws
    wl = np.sqrt(np.maximum(w, 5.0)) - 3.0
    p2 = -0.000200214257
    for c in (0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773, -0.0076224613, 0.00943887047,
              1.00167406, 2.83297682):
        p2 = c + p2 * wl
    return np.where(small, p1, p2) * y
