"""What `autofocus` returns: the refined peaks and the result, each with `to_dict` / `from_dict` (JSON-ready:
arrays become lists, non-finite scores null)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .._geometry.cameras import Camera
from .._geometry.surfaces import Surface, surface_from_dict, surface_to_dict
from .geometry import view_distance
from .layers import Layer
from .parameters import built_surface

__all__ = ["Peak", "AutofocusResult", "result_to_dict", "build_peaks"]


def _number_or_none(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _number(x, missing: float) -> float:
    return missing if x is None else float(x)


def _scores(values) -> list:
    return [_number_or_none(x) for x in values]


def _scores_array(values) -> np.ndarray:
    return np.array([_number(x, -np.inf) for x in values], np.float64)


@dataclasses.dataclass(frozen=True)
class Peak:
    """One peak of the sweep and its refinement.

    Attributes:
        index: index of the peak in the sweep.
        sweep_distance: the sweep plane's distance (m, along the view axis).
        sweep_score: its score in the sweep.
        prominence: its prominence in the sweep curve (score units).
        distance: the refined surface's distance along the view axis at the image centre (m).
        score: the refined surface's score.
        surface: the refined surface.
        converged: whether the solver reported success (`sol.result == optx.RESULTS.successful`).
        steps: solver steps taken.
    """

    index: int
    sweep_distance: float
    sweep_score: float
    prominence: float
    distance: float
    score: float
    surface: Surface
    converged: bool
    steps: int

    def to_dict(self) -> dict:
        """A JSON-ready description (the surface by `surface_to_dict`; a non-finite distance or score is
        kept as a float, which the caller may map to null)."""
        return {"index": self.index, "sweep_distance": self.sweep_distance, "sweep_score": self.sweep_score,
                "prominence": self.prominence, "distance": self.distance, "score": self.score,
                "surface": surface_to_dict(self.surface), "converged": self.converged, "steps": self.steps}

    @classmethod
    def from_dict(cls, d: dict) -> Peak:
        """The peak `to_dict` described (null numbers become NaN, a null score -inf)."""
        return cls(index=int(d["index"]), sweep_distance=_number(d["sweep_distance"], math.nan),
                   sweep_score=_number(d["sweep_score"], -math.inf), prominence=_number(d["prominence"], math.nan),
                   distance=_number(d["distance"], math.nan), score=_number(d["score"], -math.inf),
                   surface=surface_from_dict(d["surface"]), converged=bool(d["converged"]), steps=int(d["steps"]))


@dataclasses.dataclass(frozen=True)
class AutofocusResult:
    """What `autofocus` found.

    Attributes:
        surface: the fitted surface (frame "view", or "world" for "world-plane").
        kind: the surface kind that was fitted.
        distance: depth of the fitted surface along the view axis at the image centre (m).
        score: its focus score (the measure on the evaluation view).
        sweep_distances: (K,) distances of the coarse sweep (m, near to far).
        sweep_scores: (K,) their scores.
        peaks: the refined peaks, nearest first.
        chosen_peak: index into `peaks` of the one returned.
        rule, ratio: the choice rule and its score ratio.
        reason: why that peak was chosen, in words.
        evaluations: integrals computed (sweep layers including batch padding, solver evaluations of every
            vmapped start, and the final scoring of the starts).
        timings: seconds spent in "prepare", "sweep", "refine", "polish" and "total".
        downsample: the evaluation resolution's downsampling factor s.
        aperture: the aperture A (m) and `focal_px` the evaluation focal length used for the sweep step.
        step_inverse_distance: the sweep step in 1 / m.
        view_noise: the per-view noise (fraction of the mean brightness) used by the coverage correction.
        sweep_plain_scores: (K,) the plain measure of the sweep planes; `sweep_scores` is the detrended score
            (the plain one when `detrend_px` = 0; divided by the plain one when `relative`), on which the peaks
            are found.
        detrend_px: the detrending offset (pixels of disparity across the aperture; 0 = plain score).
        measure: the focus measure used.
        polish: the full-resolution polish of the chosen peak (None when off): shift (full-resolution pixels),
            window, crop (x, y, w, h) in view pixels, steps, score, view noise and the distance before it.
            `distance`, `surface` and `score` are the polished ones; `peaks` keep the evaluation-resolution
            refinement.
        relative: whether the sweep, peak and polish scores are relative (`S(u) / s(u)`, see `autofocus`).
        fixed_fraction: the fraction of the image's pixels left out of every score as image-fixed content
            (`peeropt.image_fixed_mask`; 0 when none was found or `fixed_content` was off).
        search: "layers" or "sharpness" (`AutofocusOptions.search`).
        layers: the consistency layers found by the layers search, nearest first, each with its role
            ("target", "surface" (another layer of the target's surface), "occluder", "infinity" or
            "beyond"); empty for the sharpness search. For a plane kind the peaks are the layers, the sweep
            scores their votes and the score the chosen layer's vote.
        warnings: what makes this result doubtful, in words (`search.result_warnings`: no consistency layer
            stood out, a weak chosen layer, a peak at an end of the sweep); empty when none applies.
    """

    surface: Surface
    kind: str
    distance: float
    score: float
    sweep_distances: np.ndarray
    sweep_scores: np.ndarray
    peaks: tuple[Peak, ...]
    chosen_peak: int
    rule: str
    ratio: float
    reason: str
    evaluations: int
    timings: dict
    downsample: int
    aperture: float
    focal_px: float
    step_inverse_distance: float
    view_noise: float
    sweep_plain_scores: np.ndarray | None = None
    detrend_px: float = 0.0
    polish: dict | None = None
    measure: str = ""
    relative: bool = False
    fixed_fraction: float = 0.0
    search: str = "sharpness"
    layers: tuple = ()
    warnings: tuple[str, ...] = ()

    @property
    def parameters(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self.surface.parameters().items()}

    def to_dict(self) -> dict:
        """A JSON-ready description: the surface by `surface_to_dict`, the sweep under "sweep" (non-finite
        sweep scores null), the peaks by `Peak.to_dict`. `AutofocusResult.from_dict` reads it back."""
        plain = None if self.sweep_plain_scores is None else _scores(self.sweep_plain_scores)
        return {
            "distance": self.distance,
            "kind": self.kind,
            "surface": surface_to_dict(self.surface),
            "score": self.score,
            "evaluations": self.evaluations,
            "chosen_peak": self.chosen_peak,
            "rule": self.rule,
            "ratio": self.ratio,
            "reason": self.reason,
            "peaks": [p.to_dict() for p in self.peaks],
            "sweep": {"distances": [float(d) for d in self.sweep_distances], "scores": _scores(self.sweep_scores),
                      "step_inverse_distance": self.step_inverse_distance},
            "downsample": self.downsample,
            "aperture_m": self.aperture,
            "focal_px": self.focal_px,
            "view_noise": self.view_noise,
            "timings": self.timings,
            "measure": self.measure,
            "detrend_px": self.detrend_px,
            "relative": self.relative,
            "sweep_plain_scores": plain,
            "polish": self.polish,
            "fixed_fraction": self.fixed_fraction,
            "search": self.search,
            "layers": [lay.to_dict() for lay in self.layers],
            "warnings": list(self.warnings),
        }

    @classmethod
    def from_dict(cls, d: dict) -> AutofocusResult:
        """The result `to_dict` described (null sweep scores become -inf, a null distance NaN). Keys that
        `to_dict` adds around it (e.g. the command line's "recording", "view", "roi") are ignored."""
        sweep = d["sweep"]
        plain = d.get("sweep_plain_scores")
        return cls(
            surface=surface_from_dict(d["surface"]), kind=d["kind"], distance=_number(d["distance"], math.nan),
            score=_number(d["score"], -math.inf), sweep_distances=np.asarray(sweep["distances"], np.float64),
            sweep_scores=_scores_array(sweep["scores"]), peaks=tuple(Peak.from_dict(p) for p in d["peaks"]),
            chosen_peak=int(d["chosen_peak"]), rule=d["rule"], ratio=float(d["ratio"]), reason=d["reason"],
            evaluations=int(d["evaluations"]), timings=dict(d["timings"]), downsample=int(d["downsample"]),
            aperture=float(d["aperture_m"]), focal_px=float(d["focal_px"]),
            step_inverse_distance=float(sweep["step_inverse_distance"]), view_noise=float(d["view_noise"]),
            sweep_plain_scores=None if plain is None else _scores_array(plain),
            detrend_px=float(d.get("detrend_px", 0.0)), polish=d.get("polish"), measure=d.get("measure", ""),
            relative=bool(d.get("relative", False)), fixed_fraction=float(d.get("fixed_fraction", 0.0)),
            search=str(d.get("search", "sharpness")), layers=tuple(Layer.from_dict(x) for x in d.get("layers", ())),
            warnings=tuple(str(w) for w in d.get("warnings", ())))


def result_to_dict(result: AutofocusResult) -> dict:
    """A JSON-ready description of an `AutofocusResult`: `result.to_dict()`."""
    return result.to_dict()


def build_peaks(kind: str, u: np.ndarray, sweep_scores: np.ndarray, fit, aux: dict,
                view: Camera) -> tuple[list[Peak], list[int]]:
    """The distinct refined peaks, nearest first, and for each the index of its start in `fit` (a
    `peeropt._autofocus.refine.Refinement`; a peak repeated to fill the K starts counts once).

    `u` (K,) and `sweep_scores` (K,) are the sweep's; distances are depths along the view axis at the image
    centre (at the ROI centre ray `aux["ray"]` when the centre ray misses the surface).
    """
    peaks, sources, seen = [], [], set()
    for j, (index, prominence) in enumerate(fit.starts):
        if index in seen:
            continue
        seen.add(index)
        surface = built_surface(kind, fit.ys[j], fit.brackets[j], aux)
        peaks.append(Peak(index=int(index), sweep_distance=float(1.0 / u[index]),
                          sweep_score=float(sweep_scores[index]), prominence=float(prominence),
                          distance=view_distance(surface, view, aux["ray"]), score=float(fit.scores[j]),
                          surface=surface, converged=bool(fit.converged[j]), steps=int(fit.steps[j])))
        sources.append(j)
    order = sorted(range(len(peaks)), key=lambda i: peaks[i].distance)
    return [peaks[i] for i in order], [sources[i] for i in order]
