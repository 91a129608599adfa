"""A JAX renderer of procedural occluded scenes: views of a baked scene with sensor exposure and noise.

Design (CPU speed): each surface's content is baked once on the host (`bake`) into a texture in its own
coordinates (`peeropt._scenes.model` gives content as a function of position), at 1.5 texels per pixel footprint
of the centre camera, its bands packed into one 32-bit word per texel. Leaves are rasterised per thin layer into
a code texture: which leaf candidate covers each texel (candidates are numbered by their presence value u0 and
the lowest number wins). A view then costs, per pixel (`raytrace`), a few ray-plane / ray-cylinder
intersections, one lookup per surface and per leaf layer, and analytic fence bars. A leaf candidate is present
when u0 < p; p is calibrated so that the hidden fraction of the target in the centre view equals the requested
density (presence sets are nested in p, so the fraction is monotone in p and the calibration is a quantile).

Convention (docs/conventions.md): world = the centre camera's frame (OpenCV axes, metres); poses
`T_world_camera`; pixel (0, 0) centred at (u, v) = (0, 0). Depth is the camera-frame z of the surface a pixel
sees (0 where it sees nothing). Occluder masks are 1 where an occluder (leaf or fence) is seen; the alpha of a
recording is their complement.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, UInt8

from .._geometry.cameras import Camera, Intrinsics, Pose
from .baked import SceneModel
from .raytrace import _trace

__all__ = ["Views", "render_views", "render_chunked", "render_reference"]


class Views(NamedTuple):
    """Renderings of N views.

    Attributes:
        image: (N, H, W, C) pixels in the sensor's type.
        mask: (N, H, W) bool, True where an occluder is seen (ground truth).
        depth: (N, H, W) float32 camera-frame depth of the surface seen (0 = nothing).
        clean: (N, H, W, C) the same views without occluders and without noise.
        labels: (N, H, W) uint8 what each pixel sees (`LABELS`).
        clean_labels: (N, H, W) uint8 what each pixel would see without occluders.
    """

    image: Array
    mask: Bool[Array, "n h w"]
    depth: Float[Array, "n h w"]
    clean: Array
    labels: UInt8[Array, "n h w"]
    clean_labels: UInt8[Array, "n h w"]


def _hash_u32(*keys):
    h = jnp.uint32(0x9E3779B9)
    for k in keys:
        x = h ^ (jnp.asarray(k).astype(jnp.uint32) + jnp.uint32(0x632BE5AB))
        x = x ^ (x >> 16)
        x = x * jnp.uint32(0x7FEB352D)
        x = x ^ (x >> 15)
        x = x * jnp.uint32(0x846CA68B)
        h = x ^ (x >> 16)
    return h


def _expose(model: SceneModel, spectra, index, noisy: bool):
    """Sensor: pick the bands, apply exposure (not to the thermal band), noise, and quantise."""
    v = spectra
    thermal = np.array([ch == 4 for ch in model.channels])
    v = v * jnp.where(thermal, 1.0, model.exposure)[None, None, :]
    if noisy and model.noisy:
        h, w, ch = v.shape
        pix = jnp.arange(h * w * ch, dtype=jnp.uint32).reshape(h, w, ch)
        bits = _hash_u32(pix, index, model.seed, 0x5E115)
        # Irwin-Hall: the sum of four uniform bytes is close to Gaussian (mean 510, sd 147.8).
        total = sum(((bits >> s) & 0xFF).astype(jnp.float32) for s in (0, 8, 16, 24))
        v = v + model.noise_std * (total - 510.0) / 147.8
    if model.dtype == "float32":
        return v.astype(jnp.float32)
    top = {"uint8": 255.0, "uint16": 65535.0}[model.dtype]
    return jnp.round(jnp.clip(v, 0.0, 1.0) * top).astype(model.dtype)


@eqx.filter_jit
def render_views(model: SceneModel, T_world_camera: Pose, intrinsics: Intrinsics, indices, *,
                 batch: int = 1) -> Views:
    """Render N views of a scene: jit-compiled, vmapped over `batch` poses at a time (`lax.map`), which bounds
    memory; on a CPU one at a time is fastest.

    Args:
        model: the baked scene (`build_scene_model`).
        T_world_camera: Pose batched (N,).
        intrinsics: unbatched intrinsics shared by the views (width, height static).
        indices: (N,) int image numbers that seed the sensor noise of each view.
        batch: views vmapped together (static).

    Returns:
        Views with (N, H, W, ...) arrays.
    """
    rays = intrinsics.rays(jnp.float32)

    def one(args):
        R, t, i = args
        out = _trace(model, R.astype(jnp.float32), t.astype(jnp.float32), rays)
        return Views(_expose(model, out["spectra"], i, True), out["mask"], out["depth"],
                     _expose(model, out["clean"], i, False), out["labels"], out["clean_labels"])

    xs = (T_world_camera.rotation, T_world_camera.translation, jnp.asarray(indices))
    return jax.lax.map(one, xs, batch_size=None if batch <= 1 else int(batch))


@eqx.filter_jit
def render_reference(model: SceneModel, camera: Camera):
    """The clean image of a virtual camera (no occluders, no noise): (image (H, W, C), depth (H, W),
    labels (H, W)) for an unbatched `camera`."""
    rays = camera.intrinsics.rays(jnp.float32)
    T = camera.T_world_camera
    out = _trace(model, T.rotation.astype(jnp.float32), T.translation.astype(jnp.float32), rays, occluders=False)
    return _expose(model, out["clean"], 0, False), out["clean_depth"], out["clean_labels"]


def render_chunked(model, T_world_camera: Pose, intr: Intrinsics, chunk: int, *, progress: bool = False) -> Views:
    """Render all views in chunks of a fixed size; chunks go round-robin to the local devices (with several CPU
    devices, e.g. XLA_FLAGS=--xla_force_host_platform_device_count=2, they run in parallel)."""
    n = T_world_camera.batch_shape[0]
    chunk = max(1, min(int(chunk), n))
    R = np.asarray(T_world_camera.rotation, np.float32)
    t = np.asarray(T_world_camera.translation, np.float32)
    devices = jax.local_devices()
    models = [model] if len(devices) == 1 else [jax.device_put(model, dev) for dev in devices]
    starts = list(range(0, n, chunk))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(starts), desc="rendering", unit="chunk")
    pending, parts = [], []
    for c, s in enumerate(starts):
        idx = np.arange(s, s + chunk)
        take = np.minimum(idx, n - 1)  # pad the last chunk by repeating the last view (one compiled shape)
        k = c % len(models)
        args = (Pose(jnp.asarray(R[take]), jnp.asarray(t[take])), jnp.asarray(idx))
        if len(models) > 1:
            args = jax.device_put(args, devices[k])
        pending.append((s, render_views(models[k], args[0], intr, args[1])))  # dispatched asynchronously
        # Keep at most one chunk per device in flight; collect the oldest.
        while len(pending) > len(models) - 1 and pending:
            s0, out = pending.pop(0)
            parts.append([np.asarray(a)[: min(chunk, n - s0)] for a in out])
            if bar is not None:
                bar.update(1)
    for s0, out in pending:
        parts.append([np.asarray(a)[: min(chunk, n - s0)] for a in out])
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return Views(*(np.concatenate([p[i] for p in parts]) for i in range(len(Views._fields))))


# Names that lived here before the renderer was split by concept, still importable from this module.
_MOVED = {
    "LABELS": ".baked", "SceneModel": ".baked", "occluded": ".raytrace", "Calibration": ".bake",
    "build_scene_model": ".bake", "GroundTruth": ".truth", "save_truth": ".truth", "reference_png": ".truth",
    "simulate": ".simulate", "resolve_motion": ".simulate", "load_motion_file": "peeropt._io.motion_files",
}


def __getattr__(name: str):
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(_MOVED[name], __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
