"""The one-pixel depth-of-field criterion of the autofocus experiments.

    error_px = |1 / z - 1 / z_true| * f_px * A,    within_dof = error_px <= 1

z and z_true are depths (m) along the reference view's axis (the view `peeropt.autofocus` uses by default,
image N // 2), f_px that view's focal length in pixels and A the aperture extent: the largest distance (m)
between two camera centres in the view's image plane. error_px is the disparity, in pixels, between a point on
the true plane and one on the found plane across the whole aperture: how far the two extreme views disagree
about where a point of the target lies when the integral is focused at z. Within 1 px the target is as sharp
as the sampling allows. The same definition as experiments/autofocus_accuracy.py.
"""

from __future__ import annotations

import math

__all__ = ["dof_error_px", "within_dof", "DOF_PX"]

DOF_PX = 1.0


def dof_error_px(distance: float, distance_true: float, focal_px: float, aperture: float) -> float:
    """|1 / z - 1 / z_true| f A in pixels; inf when z is not a finite positive depth."""
    z = float(distance)
    if not (math.isfinite(z) and z > 0):
        return math.inf
    return abs(1.0 / z - 1.0 / float(distance_true)) * float(focal_px) * float(aperture)


def within_dof(error_px: float) -> bool:
    return bool(error_px <= DOF_PX)
