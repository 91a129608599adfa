"""`AutofocusOptions`: every tuning parameter of `autofocus`, frozen and checked when it is built."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._errors import SurfaceError
from .._geometry.heightfield import HeightField
from .errors import AutofocusError
from .measures import MEASURES

__all__ = ["AutofocusOptions", "KINDS", "RULES", "SEARCHES", "LAYER_KINDS", "check_kind", "check_sweep_range"]

KINDS = ("plane", "tilted-plane", "world-plane", "cylinder", "half-sphere", "dem")
RULES = ("farthest", "best", "nearest")
SEARCHES = ("combined", "layers", "sharpness")
# Kinds the layers search locates by itself; the others start their shape fit at its layer.
LAYER_KINDS = ("plane", "world-plane")
# Kinds scored by the detrended score (a target's score is even in u only under fronto-parallel planes).
PLANE_KINDS = ("plane", "world-plane")


def check_kind(surface: str) -> None:
    """Raise AutofocusError unless `surface` is one of `KINDS`."""
    if surface not in KINDS:
        raise AutofocusError(f"unknown surface kind {surface!r}; known: {', '.join(KINDS)}")


def check_sweep_range(near: float | None, far: float | None) -> None:
    """Raise SurfaceError unless the given ends of the sweep range (m along the view axis) satisfy
    0 < near < far < inf; an end that is None is not checked."""
    if near is not None and not (near > 0 and math.isfinite(near)):
        raise SurfaceError(f"the sweep range starts behind the camera: near = {near} m must be positive")
    if far is not None and not (far > 0 and math.isfinite(far)):
        raise SurfaceError(f"the sweep range is empty: far = {far} m must be finite and positive")
    if near is not None and far is not None and not far > near:
        raise SurfaceError(f"the sweep range is empty: far = {far} m must be finite and larger than near = {near} m")


def _integer(name: str, value, low: int, optional: bool = False):
    if value is None and optional:
        return None
    ok = isinstance(value, (int, np.integer, float, np.floating)) and not isinstance(value, (bool, np.bool_))
    if not (ok and math.isfinite(value) and value == int(value) and value >= low):
        raise AutofocusError(f"{name} must be an integer >= {low}{' or None' if optional else ''}, got {value!r}")
    return int(value)


def _number(name: str, value, low: float, high: float = math.inf, *, open_low: bool = False,
            open_high: bool = False, optional: bool = False):
    if value is None and optional:
        return None
    ok = isinstance(value, (int, np.integer, float, np.floating)) and not isinstance(value, (bool, np.bool_))
    inside = (ok and math.isfinite(value) and (value > low if open_low else value >= low)
              and (value < high if open_high else value <= high))
    if not inside:
        lo, hi = "(" if open_low else "[", ")" if open_high else "]"
        span = f"a finite number >= {low:g}" if high == math.inf else f"in {lo}{low:g}, {high:g}{hi}"
        if open_low and high == math.inf:
            span = f"a finite number > {low:g}"
        raise AutofocusError(f"{name} must be {span}{' or None' if optional else ''}, got {value!r}")
    return float(value)


def _distance(name: str, value) -> float | None:
    if value is None:
        return None
    if not isinstance(value, (int, np.integer, float, np.floating)) or isinstance(value, (bool, np.bool_)):
        raise AutofocusError(f"{name} must be a distance in metres or None, got {value!r}")
    return float(value)


def _flag(name: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise AutofocusError(f"{name} must be True or False, got {value!r}")
    return bool(value)


@dataclasses.dataclass(frozen=True)
class AutofocusOptions:
    """How `autofocus` searches (what it focuses on, the view, surface kind and ROI, are its arguments).

    Values are checked when the options are built: a bad one raises `AutofocusError` (SurfaceError for the
    sweep range) naming the option, the value and the allowed range. `dataclasses.replace(options, ...)`
    checks again. Distances are metres along the view axis; "px" values are pixels of disparity across the
    aperture at the resolution being scored (see `peeropt._autofocus.search` for the method).
    """

    # "layers" (cross-view consistency layers; the sharpness search when no layer stands out), "combined" (the
    # farther of the layers and the sharpness searches' results) or "sharpness" (the sharpness sweep's peaks);
    # the shape kinds always use "sharpness"
    search: str = "layers"
    measure: str | None = None  # focus measure (`MEASURES` or "tenengrad"); None: "tenv" for planes, else "tenengrad"
    near: float | None = None  # nearest sweep distance (m); None: half a view width of disparity
    far: float | None = None  # farthest sweep distance (m); None: `step_px` of disparity
    peaks: int = 3  # peaks refined (starts of the vmapped solve), >= 1
    rule: str = "farthest"  # which refined peak is returned (`RULES`)
    ratio: float = 0.3  # score ratio to the best peak for "farthest" / "nearest", in [0, 1]
    step_px: float = 1.0  # sweep step (px of disparity at the evaluation resolution), > 0
    max_sweep: int = 96  # at most this many sweep planes (a longer sweep gets a coarser step), >= 2
    max_pixels: int = 96 * 96  # the evaluation view (ROI or view) is downsampled to at most this many pixels
    downsample: int | None = None  # explicit integer downsampling factor instead of `max_pixels`
    min_coverage: float = 0.5  # score pixels seen by at least this fraction of the best-covered pixel's views
    view_noise: float | None = None  # per-view noise of the coverage correction; None: from the view's raw image
    batch: int = 8  # sweep planes integrated per focal stack
    max_tilt_deg: float = 60.0  # bound of the tilts ("tilted-plane"), degrees in (0, 90)
    radius: float | None = None  # start radius / scale (m) of "cylinder" / "half-sphere"; None: footprint
    max_steps: int | None = None  # solver steps per start; None: 40 for 1 parameter, 150 for more
    tol: float = 1e-3  # solver tolerance (t in [0, 1] and the relative score), >= 0
    detrend_px: float = 2.0  # offset of the detrended score (px); 0 = plain score; planes only
    relative: bool = False  # planes: the detrended score divided by the plain one
    shape_detrend: bool = True  # "cylinder": refit on the detrended score from a grid about the plain fit
    polish: bool = True  # move the chosen surface along the view axis at full resolution
    polish_pixels: int = 128 * 128  # pixels of the polish's centred crop (the layers polish: at least 256 x 256)
    polish_px: float = 2.0  # half-width of the polish's search (full-resolution px), >= 0
    progress: bool = False  # show a progress bar on the sweep
    fixed_content: bool = False  # leave image-fixed content (stamps, dead pixels, lens dirt) out of every score
    split: bool = False  # the layers search: also the split-aperture agreement (`peeropt._autofocus.split`), rule
    # "farthest" only; off by default: false far layers at the reference study's scale (docs/autofocus_eval.md)
    # "dem": the height field whose vertical offset is fitted (`load_dem`); its grid is not compared by ==.
    dem: HeightField | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        checked = {
            "peaks": _integer("peaks", self.peaks, 1),
            "ratio": _number("ratio", self.ratio, 0.0, 1.0),
            "step_px": _number("step_px", self.step_px, 0.0, open_low=True),
            "max_sweep": _integer("max_sweep", self.max_sweep, 2),
            "max_pixels": _integer("max_pixels", self.max_pixels, 1),
            "downsample": _integer("downsample", self.downsample, 1, optional=True),
            "min_coverage": _number("min_coverage", self.min_coverage, 0.0, 1.0),
            "view_noise": _number("view_noise", self.view_noise, 0.0, optional=True),
            "batch": _integer("batch", self.batch, 1),
            "max_tilt_deg": _number("max_tilt_deg", self.max_tilt_deg, 0.0, 90.0, open_low=True, open_high=True),
            "radius": _number("radius", self.radius, 0.0, open_low=True, optional=True),
            "max_steps": _integer("max_steps", self.max_steps, 1, optional=True),
            "tol": _number("tol", self.tol, 0.0),
            "detrend_px": _number("detrend_px", self.detrend_px, 0.0),
            "polish_pixels": _integer("polish_pixels", self.polish_pixels, 1),
            "polish_px": _number("polish_px", self.polish_px, 0.0),
        }
        checked.update({k: _flag(k, getattr(self, k)) for k in ("relative", "shape_detrend", "polish", "progress",
                                                                 "fixed_content", "split")})
        if self.measure is not None and self.measure not in MEASURES and self.measure != "tenengrad":
            raise AutofocusError(f"unknown focus measure {self.measure!r} (option measure); known: "
                                 f"{', '.join(sorted(MEASURES))}, tenengrad")
        if self.search not in SEARCHES:
            raise AutofocusError(f"unknown search {self.search!r} (option search); known: {', '.join(SEARCHES)}")
        if self.rule not in RULES:
            raise AutofocusError(f"unknown peak rule {self.rule!r} (option rule); known: {', '.join(RULES)}")
        ends = {k: _distance(k, getattr(self, k)) for k in ("near", "far")}
        check_sweep_range(ends["near"], ends["far"])
        checked.update(ends)
        if self.dem is not None:
            if not isinstance(self.dem, HeightField):
                raise AutofocusError(f"dem must be a HeightField (load_dem) or None, got {type(self.dem).__name__}")
            self.dem.validate()
        if checked["relative"] and self.search != "sharpness":
            raise AutofocusError("relative=True is an option of the sharpness search: pass search='sharpness' "
                                 "(--search sharpness) with it")
        if checked["relative"] and checked["detrend_px"] == 0:
            raise AutofocusError("relative=True needs detrend_px > 0 (the detrended score), got detrend_px 0")
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    def check_for(self, surface: str) -> None:
        """Raise AutofocusError if the options do not suit the surface kind (`relative` needs a plane kind)."""
        check_kind(surface)
        if (surface == "dem") != (self.dem is not None):
            raise AutofocusError("surface 'dem' needs the option dem (a HeightField), and only it takes one; got "
                                 f"surface {surface!r} with dem={'a HeightField' if self.dem is not None else None}")
        if self.relative and surface not in PLANE_KINDS:
            raise AutofocusError(f"relative=True needs surface 'plane' or 'world-plane', got surface {surface!r}")

    def measure_for(self, surface: str) -> str:
        """The focus measure used for `surface`: `measure`, or the default of the kind ("tenv" for the planes,
        whose peak is the least pulled towards occluders; "tenengrad" for the shape fits, whose mean gradient
        energy rewards a surface sharp over the whole target)."""
        if self.measure is not None:
            return self.measure
        return "tenv" if surface in PLANE_KINDS else "tenengrad"
