"""`simulate`: a recording of a procedural scene along a camera motion, with its ground truth."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from .._geometry.cameras import Camera, Pose, pinhole_from_fov
from .._geometry.motions import Motion, motion_by_name
from .._io.motion_files import load_motion_file
from .._io.recordings import Recording
from . import model as sc
from .bake import build_scene_model
from .model import Scene
from .render import render_chunked, render_reference
from .truth import GroundTruth

__all__ = ["simulate", "resolve_motion"]


def resolve_motion(motion, aperture: float, samples: int) -> Motion:
    """A Motion as given, a reference motion by name (`motion_by_name`), or a motion file (JSON / TOML)."""
    if isinstance(motion, Motion):
        return motion
    if isinstance(motion, str) and not Path(motion).is_file() and not os.path.splitext(motion)[1]:
        return motion_by_name(motion, aperture, samples)
    return load_motion_file(motion)


def simulate(
    scene: Scene | str | os.PathLike,
    motion: Motion | str | os.PathLike = "horizontal",
    *,
    samples: int = 30,
    aperture: float = 0.15,
    size: tuple[int, int] | None = None,
    fov_deg: float | None = None,
    seed: int | None = None,
    reference: Camera | None = None,
    with_masks: bool = False,
    chunk: int = 8,
    progress: bool = False,
) -> tuple[Recording, GroundTruth]:
    """Simulate a peering recording of a scene and its ground truth.

    The centre camera sits at the world origin looking along +z; the motion's poses `T_start_camera` are
    the views' `T_world_camera`.

    Args:
        scene: a Scene or a scene TOML file.
        motion: a Motion, a reference motion name (horizontal, vertical, diagonal, rotation), or a motion file
            (see `load_motion_file`; then `samples` and `aperture` are not used).
        samples, aperture: number of views and aperture (metres) of a named motion.
        size: (width, height) overriding the scene's camera; fov_deg: its horizontal field of view (degrees).
        seed: overrides the scene's seed.
        reference: the virtual camera of the clean reference (default: the centre camera).
        with_masks: also put the true alpha (1 - occluder mask) into the recording's masks.
        chunk: views rendered per call (a fixed size, so one compilation serves any number of views).
        progress: show a progress bar.

    Returns:
        (recording, truth): a Recording in the form real data takes, and its GroundTruth.
    """
    if not isinstance(scene, Scene):
        scene = sc.load_scene(scene)
    cam = scene.camera
    if size is not None:
        cam = dataclasses.replace(cam, width=int(size[0]), height=int(size[1]))
    if fov_deg is not None:
        cam = dataclasses.replace(cam, fov_deg=float(fov_deg))
    scene = scene.replace(camera=cam, **({} if seed is None else {"seed": int(seed)}))
    mot = resolve_motion(motion, aperture, samples)
    T_world_camera = mot.T_start_camera  # world = the centre camera's frame
    intr = pinhole_from_fov(cam.fov_deg, cam.width, cam.height)
    model, cal = build_scene_model(scene, intr, T_world_camera)
    views = render_chunked(model, T_world_camera, intr, chunk, progress=progress)
    n = mot.samples
    rec = Recording(
        images=views.image,
        rotation=np.asarray(T_world_camera.rotation, np.float64),
        translation=np.asarray(T_world_camera.translation, np.float64),
        fx=np.full(n, float(intr.fx)), fy=np.full(n, float(intr.fy)),
        cx=np.full(n, float(intr.cx)), cy=np.full(n, float(intr.cy)),
        masks=(1.0 - views.mask.astype(np.float32)) if with_masks else None,
        names=tuple(f"{scene.name}_{i:04d}" for i in range(n)),
        source=f"simulated:{scene.name}",
    )
    ref_cam = reference if reference is not None else Camera(intr, Pose.identity())
    ref, ref_depth, ref_labels = (np.asarray(a) for a in render_reference(model, ref_cam))
    truth = GroundTruth(views.mask, views.depth, views.clean, views.labels, views.clean_labels, ref, ref_depth,
                        ref_labels, ref_cam, scene.target_distance_m, cal, model, scene)
    return rec, truth
