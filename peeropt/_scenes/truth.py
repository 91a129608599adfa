"""Ground truth of a simulated recording (`GroundTruth`) and how it is written to disk (`save_truth`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .._geometry.cameras import Camera
from . import model as sc
from .bake import Calibration
from .baked import LABELS, SceneModel
from .model import Scene
from .raytrace import occluded

__all__ = ["GroundTruth", "save_truth", "reference_png"]


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruth:
    """What a simulated recording really shows.

    Attributes:
        masks: (N, H, W) bool occluder masks, True = leaf or fence (the complement of alpha).
        depth: (N, H, W) float32 camera-frame depth of the surface each pixel sees (0 = nothing), metres.
        clean: (N, H, W, C) the views without occluders and noise, in the images' type.
        labels: (N, H, W) uint8 what each pixel sees (`LABELS`); clean_labels without occluders.
        reference: (H, W, C) the clean image of `reference_camera` (the centre camera unless told otherwise),
            the reference for SSIM / PSNR.
        reference_depth: (H, W) its depth; reference_labels: (H, W) its labels.
        reference_camera: the virtual camera of the reference (world origin looking along +z by default).
        target_distance: depth of the target (plane, or duct fronts), metres.
        calibration: the leaf presence threshold and the measured hidden fractions of the centre view.
        model: the baked scene, the geometry of every occluder (see `occluded`).
        scene: the scene description used (after overrides).
    """

    masks: np.ndarray
    depth: np.ndarray
    clean: np.ndarray
    labels: np.ndarray
    clean_labels: np.ndarray
    reference: np.ndarray
    reference_depth: np.ndarray
    reference_labels: np.ndarray
    reference_camera: Camera
    target_distance: float
    calibration: Calibration
    model: SceneModel
    scene: Scene

    @property
    def alpha(self) -> np.ndarray:
        """(N, H, W) float32 alpha: 1 keeps a pixel, 0 is an occluder."""
        return 1.0 - self.masks.astype(np.float32)

    def occluded(self, points_world, camera_centres) -> np.ndarray:
        """(N, P) bool: whether each camera centre (N, 3) sees each world point (P, 3) through an occluder."""
        return np.asarray(occluded(self.model, points_world, camera_centres))

    def occluder_layers(self) -> list[dict]:
        """The occluders as planes (far to near): kind, depth_m and their parameters."""
        out = []
        for kind, k in self.model.occluder_order:
            if kind == "fence":
                fz = self.scene.fence
                out.append({"kind": "fence", "depth_m": fz.distance_m, "orientation": fz.orientation,
                            "bar_width_m": fz.bar_width_m, "spacing_m": fz.spacing_m, "angle_deg": fz.angle_deg})
            else:
                out.append({"kind": "leaves", "depth_m": float(self.scene.foliage.depths_m[k]), "layer": k,
                            "probability": self.calibration.probability})
        return out

    def to_dict(self) -> dict:
        """JSON-ready numbers: target distance, densities, occluder layers, bands, sensor (what truth.json
        holds; the arrays are written beside it by `save_truth`)."""
        return self.summary()

    def summary(self) -> dict:
        """JSON-ready numbers: target distance, densities, occluder layers, bands, sensor."""
        cal = self.calibration
        return {
            "scene": self.scene.name,
            "target_distance_m": self.target_distance,
            "target_kind": self.scene.target.kind,
            "density_requested": None if self.scene.foliage is None else self.scene.foliage.density,
            "density_measured": cal.density,
            "fence_fraction": cal.fence_fraction,
            "leaf_probability": cal.probability,
            "centre_target_pixels": cal.target_pixels,
            "occluder_layers": self.occluder_layers(),
            "bands": self.scene.bands,
            "sensor": dataclasses.asdict(self.scene.sensor),
            "labels": LABELS,
            "mask_values": "1 (255 in PNG) = occluder seen; alpha = 1 - mask",
            "depth": "camera-frame z of the surface seen, metres; 0 = nothing",
            "reference_T_world_camera": np.asarray(self.reference_camera.T_world_camera.as_matrix()).tolist(),
        }


def save_truth(truth: GroundTruth, directory: Path, names: tuple[str, ...]) -> None:
    """Write ground truth under `directory` (a folder being built atomically by the caller).

    Per-view files are named after the recording's image names, so that
    `load_recording(DIR, masks=DIR / "truth" / "alpha")` finds them.
    """
    from .._io.files import write_image

    directory.mkdir(parents=True, exist_ok=True)
    n = truth.masks.shape[0]
    if len(names) != n or len(set(names)) != n:
        raise ValueError(f"need {n} distinct image names for the truth files, got {len(set(names))}")
    for sub in ("masks", "alpha", "depth", "clean", "labels"):
        (directory / sub).mkdir()
    clean_suffix = ".png" if truth.clean.shape[-1] in (1, 3) and truth.clean.dtype != np.float32 else ".npy"
    if truth.clean.dtype == np.float32 and truth.clean.shape[-1] in (1, 3):
        clean_suffix = ".tiff"
    for i in range(n):
        stem = Path(names[i]).name
        m = truth.masks[i].astype(np.uint8)
        write_image(directory / "masks" / f"{stem}.png", m * 255)
        write_image(directory / "alpha" / f"{stem}.png", (1 - m) * 255)
        write_image(directory / "depth" / f"{stem}.tiff", truth.depth[i].astype(np.float32))
        write_image(directory / "clean" / f"{stem}{clean_suffix}", truth.clean[i])
        write_image(directory / "labels" / f"{stem}.png", truth.labels[i])
    write_image(directory / "reference.png", reference_png(truth.reference, truth.scene.sensor))
    np.save(directory / "reference.npy", truth.reference, allow_pickle=False)
    write_image(directory / "reference_depth.tiff", truth.reference_depth.astype(np.float32))
    write_image(directory / "reference_labels.png", truth.reference_labels)


def reference_png(image: np.ndarray, sensor: sc.Sensor) -> np.ndarray:
    """An 8-bit grey or RGB picture of an image (first three bands of RGBN; full scale -> 255)."""
    img = image[..., :3] if image.shape[-1] >= 3 else image[..., :1]
    if img.dtype == np.uint8:
        return img
    return np.round(np.clip(img.astype(np.float64) / sensor.full_scale, 0, 1) * 255).astype(np.uint8)
