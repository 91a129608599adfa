"""The views surfaces are scored on: the downsampled evaluation view of the sweep and refinement, and the
full-resolution crop of the polish (module docstring of `peeropt._autofocus.search`, steps 1 and 6)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .._geometry.cameras import Camera, Intrinsics
from .._io.recordings import Recording
from .errors import AutofocusError
from .measures import estimate_view_noise

__all__ = ["Evaluation", "cropped_view", "scaled_view", "evaluation_scale", "downsampled_images", "evaluation_setup",
           "polish_setup", "same_intrinsics", "raw_view_noise", "downsampled_view_noise"]


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """What a kernel needs to score surfaces at one resolution.

    Attributes:
        images: (N, h, w, C) recorded images at this resolution; cameras: their (batched) cameras; alpha:
            (N, h, w) masks or None; view: the (cropped) view camera.
        view_noise: per-view noise of the coverage correction (fraction of the mean brightness), float32.
        min_coverage: the relative coverage a pixel needs to be scored, float32.
        measure: the focus measure's name.
    """

    images: jax.Array
    cameras: Camera
    alpha: jax.Array | None
    view: Camera
    view_noise: jax.Array
    min_coverage: jax.Array
    measure: str

    @property
    def arrays(self) -> tuple:
        """(images, cameras, view, alpha): the kernels' first four arguments."""
        return self.images, self.cameras, self.view, self.alpha


def cropped_view(view: Camera, roi) -> Camera:
    """The view cropped to the ROI (x, y, w, h) (the view itself when `roi` is None)."""
    if roi is None:
        return view
    x, y, w, h = roi
    intr = view.intrinsics
    return Camera(Intrinsics(intr.fx, intr.fy, intr.cx - x, intr.cy - y, w, h), view.T_world_camera)


def scaled_view(view: Camera, s: int) -> Camera:
    """The view downsampled by the integer factor `s` (its size floored, at least 8 x 8 pixels; intrinsics
    rescaled with the pixel-centre convention), the view itself for s = 1."""
    intr = view.intrinsics
    if s <= 1:
        return view
    return Camera(intr.resized(max(8, intr.width // s), max(8, intr.height // s)), view.T_world_camera)


def evaluation_scale(recording: Recording, view: Camera, roi, max_pixels: int, downsample) -> tuple[Camera, int]:
    """(the cropped, downsampled view, the factor s) of `evaluation_setup`, without touching the images."""
    cropped = cropped_view(view, roi)
    intr = cropped.intrinsics
    if downsample is None:
        downsample = max(1, math.ceil(math.sqrt(intr.width * intr.height / max_pixels)))
    s = int(downsample)
    if s < 1:
        raise AutofocusError(f"downsample must be a positive integer, got {downsample}")
    return scaled_view(cropped, s), s


def downsampled_images(recording: Recording, s: int, indices=None):
    """(images (M, h, w, C) float32, alpha (M, h, w) or None, cameras of all N images) of `evaluation_setup` as
    host arrays, for the images `indices` (None: all), each downsampled by the integer `s` (INTER_AREA)."""
    iw, ih = max(8, recording.width // s), max(8, recording.height // s)
    idx = range(len(recording)) if indices is None else [int(i) for i in indices]
    cams = recording.cameras()
    if s > 1:
        imgs = np.stack([cv2.resize(np.asarray(recording.images[i], np.float32), (iw, ih),
                                    interpolation=cv2.INTER_AREA) for i in idx])
        imgs = imgs.reshape(len(imgs), ih, iw, -1)
        alpha = None if recording.masks is None else np.stack(
            [cv2.resize(recording.masks[i], (iw, ih), interpolation=cv2.INTER_AREA) for i in idx])
        cams = Camera(cams.intrinsics.resized(iw, ih), cams.T_world_camera)
    else:
        every = indices is None
        imgs = np.asarray(recording.images if every else recording.images[list(idx)], np.float32)
        alpha = None if recording.masks is None else (recording.masks if every else recording.masks[list(idx)])
    return imgs, alpha, cams


def evaluation_setup(recording: Recording, view: Camera, roi, max_pixels: int, downsample, host: bool = False):
    """Downsampled images, cameras, alpha, the cropped, downsampled view and the factor s.

    The view is cropped to the ROI (x, y, w, h) and downsampled by the integer `downsample` (None: the least
    factor leaving at most `max_pixels` pixels), INTER_AREA, intrinsics rescaled with the pixel-centre
    convention; the recorded images are downsampled by the same factor. `host`: images and alpha as numpy
    arrays (the layers search reads them on the host), else device arrays.
    """
    view_s, s = evaluation_scale(recording, view, roi, max_pixels, downsample)
    imgs, alpha, cams = downsampled_images(recording, s)
    if host:
        return imgs, cams, None if alpha is None else np.asarray(alpha, np.float32), view_s, s
    alpha = None if alpha is None else jnp.asarray(alpha, jnp.float32)
    return jnp.asarray(imgs), cams, alpha, view_s, s


def polish_setup(recording: Recording, view: Camera, roi, max_pixels: int, host: bool = False):
    """Full-resolution images (their own dtype: uint8 stays uint8), cameras, alpha and a view cropped to the
    centre of the ROI (or the view) with at most `max_pixels` pixels; also the crop (x, y, w, h). `host`: the
    images and alpha as the recording's own host arrays (the layers polish reads a few views on the host),
    not copied into device arrays."""
    intr = view.intrinsics
    x, y, w, h = (0, 0, intr.width, intr.height) if roi is None else roi
    wc = min(w, max(8, int(math.sqrt(max_pixels * w / h))))
    hc = min(h, max(8, max_pixels // wc))
    x0, y0 = x + (w - wc) // 2, y + (h - hc) // 2
    view_c = cropped_view(view, (x0, y0, wc, hc))
    imgs = np.asarray(recording.images)
    if host:
        return imgs, recording.cameras(), recording.masks, view_c, (x0, y0, wc, hc)
    if not (imgs.dtype == np.uint8 or imgs.dtype == np.float32):
        imgs = imgs.astype(np.float32)
    alpha = None if recording.masks is None else jnp.asarray(recording.masks, jnp.float32)
    return jnp.asarray(imgs), recording.cameras(), alpha, view_c, (x0, y0, wc, hc)


def same_intrinsics(a: Camera, b: Camera) -> bool:
    """Whether two cameras have the same image size and (to 1e-6 px) the same intrinsics."""
    ia, ib = a.intrinsics, b.intrinsics
    return (ia.width, ia.height) == (ib.width, ib.height) and all(
        abs(float(getattr(ia, k)) - float(getattr(ib, k))) < 1e-6 for k in ("fx", "fy", "cx", "cy"))


def raw_view_noise(recording: Recording, view_index: int | None, images, alpha) -> float:
    """Per-view noise of the coverage model, from one raw image (weight 1) of `images`: the view's own image
    (the middle one when the view is not an image of the recording)."""
    idx = len(recording) // 2 if view_index is None else view_index
    return _one_view_noise(images[idx], None if alpha is None else alpha[idx])


def downsampled_view_noise(recording: Recording, view_index: int | None, s: int) -> float:
    """`raw_view_noise` of `evaluation_setup`'s images at factor `s`, from the one image it reads, downsampled
    alone (the same value: each image is resized on its own)."""
    idx = len(recording) // 2 if view_index is None else view_index
    imgs, alpha, _ = downsampled_images(recording, s, [idx])
    return _one_view_noise(imgs[0], None if alpha is None else alpha[0])


def _one_view_noise(image, alpha) -> float:
    # On the host: device conversions and fills compile programs of their own on a first call.
    img = np.asarray(image, np.float32)  # the polish keeps uint8 images
    w = np.ones(img.shape[:2], np.float32) if alpha is None else np.asarray(alpha, np.float32)
    return float(_view_noise_jit(img, w))


_view_noise_jit = jax.jit(estimate_view_noise)
