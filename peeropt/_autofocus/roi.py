"""The region of interest of a view or an image: one check, one argument order."""

from __future__ import annotations

import math

from .errors import AutofocusError

__all__ = ["Roi", "check_roi"]

# (x, y, w, h) in pixels: x = column and y = row of the top-left pixel, w columns, h rows.
Roi = tuple[int, int, int, int]


def check_roi(roi, width: int, height: int, *, min_size: int = 1, what: str = "image") -> Roi:
    """The ROI `(x, y, w, h)` as four ints, checked against an image of `width` x `height` pixels (W x H).

    Args:
        roi: four integers (x, y, w, h) in pixels, x = column, y = row; floats with integral values are
            accepted.
        width, height: the image's size in pixels (W columns, H rows), in this order.
        min_size: the least width and height the ROI may have (pixels).
        what: the word for the image in messages ("image", "view").

    Raises:
        AutofocusError: not four integers, empty, smaller than `min_size`, or not inside the image.
    """
    try:
        vals = [float(v) for v in roi]
        ok = len(vals) == 4 and all(math.isfinite(v) and v == int(v) for v in vals)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise AutofocusError(f"roi must be four integers (x, y, w, h) in pixels, got {roi!r}")
    x, y, w, h = (int(v) for v in vals)
    if w <= 0 or h <= 0:
        raise AutofocusError(f"roi {roi!r} is empty: width and height must be positive")
    if w < min_size or h < min_size:
        raise AutofocusError(f"roi {roi!r} is too small: width and height must be at least {min_size} pixels")
    if x < 0 or y < 0 or x + w > width or y + h > height:
        raise AutofocusError(f"roi (x={x}, y={y}, w={w}, h={h}) lies outside the {what} of {width} x {height} "
                             f"pixels (W x H): need 0 <= x, x + w <= {width}, 0 <= y, y + h <= {height}")
    return x, y, w, h
