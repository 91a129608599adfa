"""`RefineReport`: what `refine_poses` did, per level and per image."""

from __future__ import annotations

import dataclasses

import numpy as np

from .._geometry.surfaces import Surface, surface_from_dict, surface_to_dict

__all__ = ["RefineReport"]


@dataclasses.dataclass(frozen=True, eq=False)
class RefineReport:
    """The outcome of `refine_poses`.

    Attributes:
        objective: "consistency" or "sharpness"; dof, gauge: as in the options; view: the view image's index.
        levels: the downsampling factors run, coarse to fine.
        objective_before, objective_after: the objective at each level before and after its solve (consistency:
            the mean robust squared disagreement of the views, lower is better; sharpness: minus the Tenengrad of
            the integral, lower is better). Levels differ in resolution and blur: compare within a level.
        corrections: (N, 6) each image's correction (tx, ty, tz in metres, rx, ry, rz in radians; camera frame).
        translation_m: (N, 3) how far each camera centre moved, in the world frame (metres).
        rotation: (N,) the angle of each rotation correction (radians).
        at_bound: indices of the images with a correction component beyond `bound_fraction` of its bound.
        not_converged: indices of the images whose last solve stopped without meeting its tolerance.
        solver: "successful" when every image's last solve converged, else a count of those that did not.
        steps: total solver steps over every level and round.
        surface: the focal surface used (refined when `refine_surface`).
        names: the images' names; seconds: wall time.
        depth: where the view's pixels lay: "surface" or "sweep" (each at its own depth where a plane sweep
            fitted it clearly better, `RefinePosesOptions.depth`); off_surface: per level, the fraction of the
            surface's pixels the sweep moved off it (0 with "surface").
        timings: per level, seconds of each stage: "level" (its images made), "depth" (the depth sweep; 0
            with "surface"), "objective" (the objective before and after) and "solve" (the rounds).
        loss: the robust loss the consistency used ("auto" resolved by the first level's depth sweep).
    """

    objective: str
    dof: str
    gauge: str
    view: int
    levels: tuple[int, ...]
    objective_before: tuple[float, ...]
    objective_after: tuple[float, ...]
    corrections: np.ndarray
    translation_m: np.ndarray
    rotation: np.ndarray
    at_bound: tuple[int, ...]
    not_converged: tuple[int, ...]
    solver: str
    steps: int
    surface: Surface
    names: tuple[str, ...]
    seconds: float
    depth: str = "surface"
    off_surface: tuple[float, ...] = ()
    timings: tuple[dict, ...] = ()
    loss: str = "charbonnier"

    def to_dict(self) -> dict:
        """A JSON-ready description; `RefineReport.from_dict` reads it back."""
        return {
            "objective": self.objective, "dof": self.dof, "gauge": self.gauge, "view": self.view,
            "levels": list(self.levels), "objective_before": list(self.objective_before),
            "objective_after": list(self.objective_after),
            "images": [{"name": n, "correction": [float(v) for v in c], "translation_m": [float(v) for v in t],
                        "rotation": float(r)}
                       for n, c, t, r in zip(self.names, self.corrections, self.translation_m, self.rotation,
                                             strict=True)],
            "at_bound": list(self.at_bound), "not_converged": list(self.not_converged), "solver": self.solver,
            "steps": self.steps, "surface": surface_to_dict(self.surface), "seconds": self.seconds,
            "depth": self.depth, "off_surface": list(self.off_surface),
            "timings": [dict(t) for t in self.timings], "loss": self.loss,
        }

    @classmethod
    def from_dict(cls, d: dict) -> RefineReport:
        """The report `to_dict` described."""
        images = d["images"]
        return cls(
            objective=d["objective"], dof=d["dof"], gauge=d["gauge"], view=int(d["view"]),
            levels=tuple(int(f) for f in d["levels"]),
            objective_before=tuple(float(v) for v in d["objective_before"]),
            objective_after=tuple(float(v) for v in d["objective_after"]),
            corrections=np.array([e["correction"] for e in images], np.float64).reshape(-1, 6),
            translation_m=np.array([e["translation_m"] for e in images], np.float64).reshape(-1, 3),
            rotation=np.array([e["rotation"] for e in images], np.float64),
            at_bound=tuple(int(i) for i in d["at_bound"]), not_converged=tuple(int(i) for i in d["not_converged"]),
            solver=d["solver"], steps=int(d["steps"]), surface=surface_from_dict(d["surface"]),
            names=tuple(e["name"] for e in images), seconds=float(d["seconds"]),
            depth=str(d.get("depth", "surface")), off_surface=tuple(float(v) for v in d.get("off_surface", ())),
            timings=tuple({k: float(v) for k, v in t.items()} for t in d.get("timings", ())),
            loss=str(d.get("loss", "charbonnier")),
        )

    @property
    def max_translation_m(self) -> float:
        """The largest camera-centre move (metres)."""
        return float(np.linalg.norm(self.translation_m, axis=1).max()) if len(self.names) else 0.0
