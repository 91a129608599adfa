"""Lens distortion in OpenCV's models, removed on load: distorted images resampled to pinhole images.

Coordinates: `(x, y)` are normalised image coordinates `(X / Z, Y / Z)` in the OpenCV camera frame; pixels are
`u = fx * x + cx`, `v = fy * y + cy` with the centre of pixel (row 0, column 0) at (0, 0) (docs/conventions.md).

Models (OpenCV's, which COLMAP's and nerfstudio's camera models map onto exactly):
- `"radtan"`: radial-tangential (rational when 8 coefficients are given), `coeffs = (k1, k2, p1, p2[, k3[, k4, k5,
  k6]])` in `cv2.projectPoints` order: with `r2 = x² + y²`, `radial = (1 + k1 r2 + k2 r2² + k3 r2³) / (1 + k4 r2 +
  k5 r2² + k6 r2³)`, `x_d = x radial + 2 p1 x y + p2 (r2 + 2 x²)`, `y_d = y radial + p1 (r2 + 2 y²) + 2 p2 x y`.
- `"fisheye"`: OpenCV's fisheye (equidistant) model, `coeffs = (k1, k2, k3, k4)`: `theta = atan(r)`,
  `theta_d = theta (1 + k1 theta² + k2 theta⁴ + k3 theta⁶ + k4 theta⁸)`, `(x_d, y_d) = (x, y) theta_d / r`.

`undistort` resamples each image to the pinhole camera with the SAME fx, fy, cx, cy and size: output pixel (u, v)
takes the distorted image's value at the distorted position of its ray (`cv2.initUndistortRectifyMap`, or the
`cv2.fisheye` one, then `cv2.remap`: bilinear for pixels, nearest for masks). Output pixels whose distorted
position falls outside the hull of the distorted image's pixel centres get alpha 0.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from .._errors import RecordingError

__all__ = ["Distortion", "undistort_images"]

_COUNTS = {"radtan": (4, 5, 8), "fisheye": (4,)}


@dataclasses.dataclass(frozen=True)
class Distortion:
    """A lens distortion: `model` "radtan" or "fisheye" and its coefficients (see the module docstring)."""

    model: str = "radtan"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.model not in _COUNTS:
            raise RecordingError(f"unknown distortion model '{self.model}' (expected 'radtan' or 'fisheye')")
        coeffs = tuple(float(c) for c in self.coeffs)
        if len(coeffs) not in _COUNTS[self.model]:
            raise RecordingError(
                f"{self.model} distortion takes {' or '.join(map(str, _COUNTS[self.model]))} coefficients, "
                f"got {len(coeffs)}"
            )
        if not all(np.isfinite(coeffs)):
            raise RecordingError(f"{self.model} distortion coefficients must be finite, got {coeffs}")
        object.__setattr__(self, "coeffs", coeffs)

    @property
    def is_zero(self) -> bool:
        return not any(self.coeffs)

    def describe(self) -> str:
        fisheye = self.model == "fisheye"
        names = ("k1", "k2", "k3", "k4") if fisheye else ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
        return f"{self.model} " + ", ".join(f"{n}={c:.6g}" for n, c in zip(names, self.coeffs, strict=False))

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Normalised undistorted (..., 2) coordinates to distorted ones (float64)."""
        xy = np.asarray(xy, np.float64)
        pts = np.concatenate([xy.reshape(-1, 2), np.ones((xy.size // 2, 1))], axis=1)[:, None, :]
        zero = np.zeros(3)
        if self.model == "fisheye":
            out, _ = cv2.fisheye.projectPoints(pts, zero, zero, np.eye(3), np.array(self.coeffs))
        else:
            out, _ = cv2.projectPoints(pts, zero, zero, np.eye(3), np.array(self.coeffs))
        return out.reshape(xy.shape)

    def undistort_points(self, xy_d: np.ndarray) -> np.ndarray:
        """Normalised distorted (..., 2) coordinates to undistorted ones (OpenCV's iterative inverse)."""
        xy_d = np.asarray(xy_d, np.float64)
        pts = xy_d.reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
        undistort = cv2.fisheye.undistortPoints if self.model == "fisheye" else cv2.undistortPoints
        out = undistort(pts, np.eye(3), np.array(self.coeffs), None, None, None, crit)
        return out.reshape(xy_d.shape)

    def maps(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int):
        """(map_u, map_v): (H, W) float32 distorted pixel positions of each pinhole pixel (same K and size)."""
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        D = np.array(self.coeffs)
        if self.model == "fisheye":
            return cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, (width, height), cv2.CV_32FC1)
        return cv2.initUndistortRectifyMap(K, D, None, K, (width, height), cv2.CV_32FC1)


def _remap(image: np.ndarray, map_u: np.ndarray, map_v: np.ndarray, interpolation: int) -> np.ndarray:
    """`cv2.remap` of an (H, W, C) or (H, W) array, band by band beyond 4 bands; outside samples are 0."""
    if image.ndim == 3 and image.shape[2] > 4:
        return np.stack([_remap(image[..., c], map_u, map_v, interpolation) for c in range(image.shape[2])], -1)
    out = cv2.remap(image, map_u, map_v, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(image.shape)


def undistort_images(
    images: np.ndarray, masks: np.ndarray | None, intrinsics: np.ndarray, distortions: list[Distortion]
) -> tuple[np.ndarray, np.ndarray | None]:
    """Resample distorted images to pinhole images with the same intrinsics and size.

    Args:
        images: (N, H, W, C) in their stored type.
        masks: optional (N, H, W) float32 alpha of the distorted images.
        intrinsics: (N, 4) fx, fy, cx, cy in pixels (peeropt's pixel-centre convention).
        distortions: N `Distortion`s; images whose distortion is zero are not resampled.

    Returns:
        (images, masks): the pinhole images in the same type, and alpha (N, H, W) that is 0 where a pinhole pixel
        has no data (its distorted position lies outside the image) and the nearest distorted mask value
        elsewhere; None when no masks were given and every pixel has data.
    """
    n, h, w = images.shape[:3]
    out = images.copy()
    alpha = np.ones((n, h, w), np.float32) if masks is None else masks.astype(np.float32, copy=True)
    cache: dict = {}
    for i in range(n):
        dist = distortions[i]
        if dist.is_zero:
            continue
        key = (dist, *map(float, intrinsics[i]))
        if key not in cache:
            map_u, map_v = dist.maps(*map(float, intrinsics[i]), w, h)
            inside = (map_u >= 0) & (map_u <= w - 1) & (map_v >= 0) & (map_v <= h - 1)
            cache[key] = (map_u, map_v, inside)
        map_u, map_v, inside = cache[key]
        out[i] = _remap(images[i], map_u, map_v, cv2.INTER_LINEAR)
        alpha[i] = np.where(inside, _remap(alpha[i], map_u, map_v, cv2.INTER_NEAREST), 0.0)
    if masks is None and np.all(alpha == 1.0):
        return out, None
    return out, alpha
