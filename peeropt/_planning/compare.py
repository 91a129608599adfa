"""Compare peering motions on a procedural scene: plan, render each motion, integrate, score against the truth."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .._robot.reach import REFERENCE_MOTIONS

__all__ = ["MotionResult", "integral_quality", "compare_motions", "REFERENCE_MOTIONS"]


@dataclasses.dataclass(frozen=True)
class MotionResult:
    """One motion's outcome.

    Attributes:
        name: motion name ("rotation", "horizontal", "diagonal" or "optimised plan").
        aperture_m: the aperture it was run at (None for the plan).
        recording, truth: the simulated recording and its ground truth.
        integral: (H, W) grey integral focused on the target, in [0, 1] of full scale.
        weight: (H, W) views per pixel.
        ssim, psnr_db: against the clean reference on pixels at least half of the views cover.
        seen_fraction, mean_visibility: exact visibility of the target points (from the planner's evaluation).
    """

    name: str
    aperture_m: float | None
    recording: object
    truth: object
    integral: np.ndarray
    weight: np.ndarray
    ssim: float
    psnr_db: float
    seen_fraction: float
    mean_visibility: float


def integral_quality(rec, truth, distance: float | None = None):
    """(grey integral in [0, 1], weight, SSIM, PSNR) of the integral on the plane at `distance` (default: the
    target) against the clean reference, on pixels at least half of the views cover.

    The integral is made from the reference's own camera (`truth.reference_camera`), not the default view (the
    middle image's camera): a planned motion's middle image can sit anywhere in the reach, and an integral
    seen from there is misregistered against the reference.
    """
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    from .._geometry.surfaces import Plane
    from .._integrate.api import integrate

    d = float(truth.target_distance if distance is None else distance)
    out = integrate(rec, Plane.at_distance(d), truth.reference_camera)
    img = np.asarray(out.image).mean(-1) / rec.value_max
    ref = np.asarray(truth.reference, np.float32).mean(-1) / rec.value_max
    w = np.asarray(out.weight)
    covered = w >= 0.5 * len(rec)
    if not covered.any():
        return img, w, float("nan"), float("nan")
    ssim = structural_similarity(ref * covered, img * covered, data_range=1.0)
    psnr = peak_signal_noise_ratio(ref[covered], img[covered], data_range=1.0)
    return img, w, float(ssim), float(psnr)


def compare_motions(scene, reach, *, samples: int = 30, objective: str = "contrast", size=(256, 192),
                    grid=(64, 48), plan_width: int = 160, progress: bool = False):
    """Plan a motion for `scene` inside `reach`, and render, integrate and score it with the reference motions.

    Each reference motion runs at the largest aperture the reach allows for it; all use `samples` views. The
    objective decides how the integrals are made, as it decides what the plan optimises: "contrast" (mean
    visibility and low spread) integrates without masks, "coverage" (target points seen by at least one view)
    integrates with the true occlusion masks.

    Returns:
        (plan, results: dict name -> MotionResult, timings: dict stage -> seconds).
    """
    from .._scenes.render import simulate
    from .plan import plan as make_plan

    timings = {}
    t0 = time.perf_counter()
    p = make_plan(scene, reach, samples=samples, objective=objective, grid=tuple(grid), width=int(plan_width),
                  progress=progress)
    timings["plan"] = time.perf_counter() - t0
    todo = [(name, name, p.references[name]["aperture_m"], p.references[name]) for name in REFERENCE_MOTIONS]
    todo.append(("optimised plan", p.motion, None, p.predicted))
    results = {}
    t0 = time.perf_counter()
    for label, motion, aperture, measures in todo:
        rec, truth = simulate(scene, motion, samples=samples, aperture=aperture or 0.1, size=tuple(size),
                              with_masks=objective == "coverage")
        img, w, ssim, psnr = integral_quality(rec, truth)
        results[label] = MotionResult(label, aperture, rec, truth, img, w, ssim, psnr,
                                      float(measures["seen_fraction"]), float(measures["mean_visibility"]))
    timings["render + integrate"] = time.perf_counter() - t0
    return p, results, timings
