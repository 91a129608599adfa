"""`RefinePosesOptions`: every setting of `refine_poses`, checked when it is made."""

from __future__ import annotations

import dataclasses
import math

from .._errors import OptionError

__all__ = ["RefinePosesOptions", "DOFS", "OBJECTIVES", "GAUGES", "SOLVERS", "DEPTHS", "EXPOSURES"]

DOFS = ("all", "translation", "in-plane")
OBJECTIVES = ("consistency", "sharpness")
GAUGES = ("view", "mean")
SOLVERS = ("gauss-newton", "levenberg-marquardt")
RESIDUALS = ("charbonnier", "geman-mcclure")  # the robust residuals of `objective.robust`
LOSSES = ("auto",) + RESIDUALS
# loss "auto": the bounded loss where the first level's depth sweep moves at least this fraction of the view's
# pixels off the surface (occluders in front, no masks); docs/refine_poses.md
AUTO_BOUNDED_OFF_SURFACE = 0.01
TEMPLATES = ("mean", "median")
DEPTHS = ("auto", "surface", "sweep")
EXPOSURES = ("match", "none")


@dataclasses.dataclass(frozen=True)
class RefinePosesOptions:
    """How `refine_poses` corrects the poses.

    Attributes:
        dof: which components each image's correction has: "all" (translation and rotation, 6), "translation"
            (3) or "in-plane" (the translation along the camera's own x and y axes, 2: the aperture plane of a
            fronto-parallel recording).
        levels: downsampling factors from coarse to fine (integers >= 1); each level starts from the last one's
            corrections. The images are box-averaged by the factor (and blurred, see `blur_px`).
        max_translation: bound on each translation component of a correction (metres, camera frame).
        max_rotation: bound on each rotation component of a correction (radians, axis-angle in the camera frame).
            Bounds are enforced by the reparameterisation `bound * tanh(z)`.
        objective: "consistency" (the views' disagreement on the surface: each view's robust squared difference to
            the mean of the others) or "sharpness" (the negative Tenengrad of the integral).
        gauge: what holds the solution in place: "view" (the view image's pose is not corrected) or "mean" (the
            mean correction is zero).
        view: index of the image whose camera is the virtual view (default: the middle one, N // 2).
        solver: consistency: "gauss-newton" (a damped Gauss-Newton loop per image, the default) or
            "levenberg-marquardt" (`optx.LevenbergMarquardt`); sharpness always runs `optx.BFGS`.
        rounds: consistency: alternations per level between the template (the mean of the other views) and the
            per-image solves.
        max_steps: solver steps per image and round (consistency) or per level (sharpness).
        rtol, atol: the solvers' tolerances; for the consistency solves a step of z (the corrections in units
            of their bounds, see `corrections`) below `atol + rtol |z|` has converged.
        robust_scale: scale c of the robust residual e / (1 + (e / c)^2)^(1/4) (in units of the mean brightness):
            differences well above c (occluders, specularities) count like |e| rather than e^2.
        loss: "charbonnier", "geman-mcclure" (bounded: an occluder pixel pulls no more than c; see
            `objective.robust`) or "auto" (the default): geman-mcclure where the first level's depth sweep moves
            at least `AUTO_BOUNDED_OFF_SURFACE` (1 %) of the view's pixels off the surface (occluders in front,
            no masks), else charbonnier (masks, a clean surface, or no sweep). `RefineReport.loss` says which.
        template: what each view is compared with: "mean" (the mean of the other views) or "median" (the median
            of every view: robust to occluders that masks do not remove).
        blur_px: Gaussian blur (standard deviation, pixels of the level) applied to the images of every level but
            the finest (which keeps its detail for precision).
        min_other_weight: a surface pixel counts for image i only where the other views' weights sum to at least
            this much (views without masks count 1 each).
        prior: consistency: weight of the pull of each correction towards 0 (relative to its bound, per surface
            pixel); it settles the directions the data leave free (on one plane, a camera's shift against its
            turn) at the smallest correction. 0 turns it off.
        exposure: "match" (default): each image's grey values are brought to the recording's typical median and
            spread first (over its kept pixels; gain clamped to 0.5-2), so that per-frame exposure or offset
            changes (auto exposure, a thermal camera's drifting offset) are not read as misalignment; "none"
            compares the values as recorded.
        mask_threshold: with masks, a pixel counts only where its mask is at least this (0 keeps the soft
            weights): pixels on an occluder's edge mix its value into the target's, and a soft weight only scales
            them down (on an independent thermal scene with the true, antialiased masks the alignment error after
            refinement was 2.91 px with the soft weights and 0.10 px with them made hard).
        refine_surface: also refine the focal surface's offset along its normal (planes only). The distance of a
            plane and the scale of the camera translations trade off; use it with the "view" gauge.
        bound_fraction: a correction component beyond this fraction of its bound is reported as at the bound.
        depth: where each view pixel's point lies: "surface" (on the focal surface), "sweep" (at its own depth
            from a plane sweep of the views once per level, where that fits clearly better than the surface:
            occluders then agree at their own depths instead of pulling the cameras until they line up on the
            surface; `peeropt._refine.depth`) or "auto" (the default: "sweep" when the recording has no masks,
            at least 20 images and a single surface, "surface" otherwise: masks already keep the occluders out,
            and with few views chance agreements at wrong depths cost more than the sweep gains).
        depth_range: the sweep's near and far end, as fractions of the surface's depth at the view's centre.
        depth_step_px: the sweep's plane step, pixels of disparity across the aperture at each level.
        depth_margin: a pixel leaves the surface only where a sweep plane's cost is below this fraction of the
            cost on the surface (texture-less pixels and the target stay on it).
    """

    dof: str = "all"
    levels: tuple[int, ...] = (8, 4, 2)
    max_translation: float = 0.1
    max_rotation: float = 0.02
    objective: str = "consistency"
    gauge: str = "view"
    view: int | None = None
    solver: str = "gauss-newton"
    rounds: int = 4
    max_steps: int = 12
    rtol: float = 1e-3
    atol: float = 1e-3
    robust_scale: float = 0.1
    loss: str = "auto"
    template: str = "mean"
    blur_px: float = 1.0
    min_other_weight: float = 1.0
    prior: float = 0.01
    refine_surface: bool = False
    bound_fraction: float = 0.95
    depth: str = "auto"
    depth_range: tuple[float, float] = (0.1, 1.0)
    depth_step_px: float = 1.0
    depth_margin: float = 0.7
    exposure: str = "match"
    mask_threshold: float = 0.99

    def __post_init__(self):
        object.__setattr__(self, "levels", tuple(self.levels) if not isinstance(self.levels, int)
                           else (self.levels,))
        _choice(self.dof, DOFS, "dof")
        _choice(self.objective, OBJECTIVES, "objective")
        _choice(self.gauge, GAUGES, "gauge")
        _choice(self.solver, SOLVERS, "solver")
        _choice(self.loss, LOSSES, "loss")
        _choice(self.template, TEMPLATES, "template")
        _choice(self.depth, DEPTHS, "depth")
        _choice(self.exposure, EXPOSURES, "exposure")
        try:
            near, far = (float(v) for v in self.depth_range)
        except (TypeError, ValueError):
            raise OptionError(f"depth_range must be two numbers (near, far), got {self.depth_range!r}") from None
        if not (math.isfinite(near) and math.isfinite(far) and 0.0 < near < far):
            raise OptionError(f"depth_range must satisfy 0 < near < far, got {self.depth_range!r}")
        object.__setattr__(self, "depth_range", (near, far))
        _positive(self.depth_step_px, "depth_step_px")
        if not 0.0 < float(self.depth_margin) <= 1.0:
            raise OptionError(f"depth_margin must be in (0, 1], got {self.depth_margin!r}")
        if self.depth == "sweep" and self.refine_surface:
            raise OptionError("depth='sweep' places pixels off the surface; it cannot refine the surface as well "
                              "(refine_surface=True): use depth='surface'")
        if not self.levels or any(not isinstance(f, int) or isinstance(f, bool) or f < 1 for f in self.levels):
            raise OptionError(f"levels must be integer downsampling factors >= 1, got {self.levels!r}")
        for name in ("max_translation", "max_rotation", "robust_scale", "rtol", "atol"):
            _positive(getattr(self, name), name)
        if self.max_rotation >= math.pi / 2:
            raise OptionError(f"max_rotation must be below pi / 2 radians, got {self.max_rotation!r}")
        for name in ("rounds", "max_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise OptionError(f"{name} must be a positive integer, got {v!r}")
        if not (math.isfinite(float(self.blur_px)) and self.blur_px >= 0):
            raise OptionError(f"blur_px must be >= 0, got {self.blur_px!r}")
        if not (math.isfinite(float(self.prior)) and self.prior >= 0):
            raise OptionError(f"prior must be >= 0, got {self.prior!r}")
        if not (math.isfinite(float(self.min_other_weight)) and self.min_other_weight > 0):
            raise OptionError(f"min_other_weight must be positive, got {self.min_other_weight!r}")
        if not (math.isfinite(float(self.mask_threshold)) and 0.0 <= float(self.mask_threshold) <= 1.0):
            raise OptionError(f"mask_threshold must be in [0, 1], got {self.mask_threshold!r}")
        if not 0.0 < float(self.bound_fraction) < 1.0:
            raise OptionError(f"bound_fraction must be in (0, 1), got {self.bound_fraction!r}")
        if self.view is not None and (not isinstance(self.view, int) or isinstance(self.view, bool)):
            raise OptionError(f"view must be an image index or None, got {self.view!r}")

    @property
    def components(self) -> tuple[bool, ...]:
        """Which of the six components (tx, ty, tz, rx, ry, rz; camera frame) are free."""
        return {"all": (True,) * 6, "translation": (True,) * 3 + (False,) * 3,
                "in-plane": (True, True) + (False,) * 4}[self.dof]


def _choice(value, options, name: str) -> None:
    if value not in options:
        raise OptionError(f"{name} must be one of {', '.join(options)}, got {value!r}")


def _positive(value, name: str) -> None:
    try:
        ok = math.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise OptionError(f"{name} must be a positive number, got {value!r}")
