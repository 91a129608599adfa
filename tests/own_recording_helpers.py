"""A small asymmetric simulated recording (H != W, off-centre principal point, turned cameras in a turned world)
and writers of it as a COLMAP model and a nerfstudio transforms.json, for the readers' tests."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

import peeropt as po
from peeropt._scenes.synthetic import smooth_texture

WIDTH, HEIGHT = 72, 48
FX, FY, CX, CY = 60.0, 62.5, 40.25, 21.75  # dyadic: COLMAP's and nerfstudio's +0.5 shift stays exact
DISTANCE = 4.0
OPENGL = np.diag([1.0, -1.0, -1.0])


def _rot(rx, ry, rz):
    """Rz(rz) Ry(ry) Rx(rx) in float64 (exactly orthonormal to rounding)."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# A world turned far from the cameras' frame, so a swapped axis or a transposed rotation cannot pass.
R_WORLD_LOCAL = _rot(0.7, -1.1, 2.3)
T_WORLD_LOCAL = np.array([3.0, -2.0, 5.0])


def local_poses(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Cameras on a 40 cm diagonal at Z = 0 of the local frame, each turned by a few degrees about every axis."""
    s = np.linspace(-1.0, 1.0, n)
    R = np.stack([_rot(0.05 * a, -0.08 * a, 0.06 * a * a) for a in s])
    t = np.stack([[0.2 * a, 0.1 * a, 0.03 * a * a] for a in s])
    return R, t


def render_rays(R_local: np.ndarray, t_local: np.ndarray, rays_camera: np.ndarray) -> np.ndarray:
    """The target plane Z = DISTANCE of the local frame along camera rays (H, W, 3): float64 (H, W)."""
    d = rays_camera @ R_local.T
    lam = (DISTANCE - t_local[2]) / d[..., 2]
    X = t_local + d * lam[..., None]
    return smooth_texture(X[..., 0], X[..., 1])


def pinhole_rays() -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
    return np.stack([(uu - CX) / FX, (vv - CY) / FY, np.ones_like(uu)], -1)


def simulated(n: int = 5, rays: np.ndarray | None = None) -> po.Recording:
    """The recording of `n` pinhole cameras (or of cameras with the given per-pixel rays), float32 grey."""
    rays = pinhole_rays() if rays is None else rays
    R, t = local_poses(n)
    images = np.stack([render_rays(R[i], t[i], rays) for i in range(n)])[..., None].astype(np.float32)
    return po.Recording(
        images=images,
        rotation=R_WORLD_LOCAL @ R,
        translation=t @ R_WORLD_LOCAL.T + T_WORLD_LOCAL,
        fx=np.full(n, FX), fy=np.full(n, FY), cx=np.full(n, CX), cy=np.full(n, CY),
        names=tuple(f"im{i:02d}.tiff" for i in range(n)),
        source="simulated",
    )


def write_images(rec: po.Recording, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for name, image in zip(rec.names, rec.images, strict=True):
        po.write_image(directory / name, image)


def write_colmap(rec: po.Recording, model_dir: Path, *, text: bool = False, model: str = "PINHOLE",
                 extra: tuple[float, ...] = ()) -> Path:
    """`rec` as a COLMAP model (image ids in reverse name order; the camera's params in COLMAP's pixel
    convention: fx, fy, cx + 0.5, cy + 0.5, then `extra`)."""
    import pycolmap

    recon = pycolmap.Reconstruction()
    f = (FX,) if model.startswith("SIMPLE") or model.startswith("RADIAL") else (FX, FY)
    params = [*f, CX + 0.5, CY + 0.5, *extra]
    recon.add_camera_with_trivial_rig(
        pycolmap.Camera(model=model, width=rec.width, height=rec.height, params=params, camera_id=1))
    for i, name in enumerate(rec.names):
        R_camera_world = rec.rotation[i].T
        t_camera_world = -R_camera_world @ rec.translation[i]
        image = pycolmap.Image(name=name, camera_id=1, image_id=len(rec) - i)
        recon.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R_camera_world),
                                                                   t_camera_world))
    model_dir.mkdir(parents=True, exist_ok=True)
    (recon.write_text if text else recon.write_binary)(str(model_dir))
    return model_dir


def transforms_doc(rec: po.Recording, *, image_prefix: str = "./images/", drop_suffix: bool = False,
                   **camera) -> dict:
    """`rec` as a transforms.json document (camera -> world in OpenGL camera axes)."""
    frames = []
    for i, name in enumerate(rec.names):
        M = np.eye(4)
        M[:3, :3] = rec.rotation[i] @ OPENGL
        M[:3, 3] = rec.translation[i]
        stem = Path(name).stem if drop_suffix else name
        frames.append({"file_path": image_prefix + stem, "transform_matrix": M.tolist()})
    doc = {"camera_model": "OPENCV", "fl_x": FX, "fl_y": FY, "cx": CX + 0.5, "cy": CY + 0.5,
           "w": rec.width, "h": rec.height, **camera, "frames": frames}
    return doc


def write_transforms(rec: po.Recording, directory: Path, **kwargs) -> Path:
    write_images(rec, directory / "images")
    path = directory / "transforms.json"
    path.write_text(json.dumps(transforms_doc(rec, **kwargs), indent=1))
    return path


def assert_same_cameras(loaded: po.Recording, truth: po.Recording) -> None:
    """Poses within 1e-6 m (and rotations within 1e-9), intrinsics exact."""
    assert len(loaded) == len(truth) and loaded.names == truth.names
    np.testing.assert_allclose(loaded.translation, truth.translation, atol=1e-6, rtol=0)
    np.testing.assert_allclose(loaded.rotation, truth.rotation, atol=1e-9, rtol=0)
    for key in ("fx", "fy", "cx", "cy"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(truth, key), err_msg=key)


def integral(rec: po.Recording) -> np.ndarray:
    out = po.integrate(rec, po.Plane.at_distance(DISTANCE))
    return np.asarray(out.image)[..., 0], np.asarray(out.weight)

