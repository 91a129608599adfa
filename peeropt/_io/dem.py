"""Digital elevation models as focal surfaces: a GeoTIFF, or an 8/16-bit PNG with a JSON sidecar, read into a
`HeightField` (docs/dem.md).

GeoTIFF (`.tif`, `.tiff`; needs tifffile, `pip install peeropt[dem]`): the first image's values are the heights
(m); ModelPixelScaleTag (Sx, Sy, Sz) and ModelTiepointTag (I, J, K, X, Y, Z) place it: raster point (I, J) is
the model point (X, Y), x grows by Sx per column and y falls by Sy per row (GeoTIFF's north-up convention, so
the field's spacing is (Sx, -Sy)). Raster points are pixel corners unless GTRasterTypeGeoKey says PixelIsPoint;
the grid points of the field are the pixel centres. An axis-aligned ModelTransformationTag may stand for the
two. GDAL's nodata value (tag 42113) marks missing heights.

PNG (`.png`) + sidecar `<same stem>.json` with exactly the keys
    origin_x, origin_y: world x, y (m) of the centre of pixel (row 0, column 0);
    pixel_size: metres between pixel centres (> 0), columns along +x, rows along +y;
    height_min, height_max: the heights (m) of the values 0 and the largest value (255 or 65535);
pixel value v has height height_min + (height_max - height_min) * v / 255 (8-bit) or / 65535 (16-bit).

Missing heights (non-finite values, GDAL nodata) are refused, not filled: a DemError names how many and the first
one; fill them before loading. Heights are taken as world z values (see `HeightField`); `negate=True` stores
minus them, for an elevation model (up) and a world frame whose z points down (AOS recordings).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .._errors import PeeroptError
from .._geometry.heightfield import HeightField
from .files import read_image

__all__ = ["DemError", "load_dem", "SIDECAR_KEYS"]

SIDECAR_KEYS = ("origin_x", "origin_y", "pixel_size", "height_min", "height_max")
_PIXEL_SCALE, _TIEPOINT, _TRANSFORM, _GEOKEYS, _NODATA = 33550, 33922, 34264, 34735, 42113
_RASTER_TYPE_KEY, _PIXEL_IS_POINT = 1025, 2


class DemError(PeeroptError, ValueError):
    """A digital elevation model could not be read: the message names the file and the problem."""


def load_dem(path: str | os.PathLike, *, offset: float = 0.0, negate: bool = False) -> HeightField:
    """The `HeightField` of a GeoTIFF or a PNG + JSON sidecar (module docstring), at vertical `offset` (m).

    Raises:
        DemError: a missing or unreadable file, missing geo tags or sidecar keys, a bad pixel size, missing
            (non-finite / nodata) heights, fewer than 2 x 2 heights, tifffile not installed for a GeoTIFF.
    """
    path = Path(path)
    if not path.is_file():
        raise DemError(f"{path}: DEM file not found")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        heights, origin, spacing = _read_geotiff(path)
    elif suffix == ".png":
        heights, origin, spacing = _read_png(path)
    else:
        raise DemError(f"{path}: a DEM is a GeoTIFF (.tif, .tiff) or a PNG with a JSON sidecar, not '{suffix}'")
    _check_grid(path, heights, spacing)
    if not math.isfinite(float(offset)):
        raise DemError(f"{path}: the offset {offset} is not finite")
    heights = -heights if negate else heights
    return HeightField.create(heights.astype(np.float32), origin, spacing, offset=float(offset))


def _check_grid(path: Path, heights: np.ndarray, spacing) -> None:
    if heights.ndim != 2 or heights.shape[0] < 2 or heights.shape[1] < 2:
        raise DemError(f"{path}: a DEM needs a grid of at least 2 x 2 heights, got shape {heights.shape}")
    bad = ~np.isfinite(heights)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DemError(f"{path}: {int(bad.sum())} of {heights.size} heights are missing (nodata or not finite), "
                       f"the first at row {r}, column {c}; fill them before loading")
    if not all(math.isfinite(s) and s != 0 for s in spacing):
        raise DemError(f"{path}: the pixel size must be finite and non-zero, got {list(spacing)}")


def _read_geotiff(path: Path):
    try:
        import tifffile
    except ImportError:
        raise DemError(f"{path}: reading a GeoTIFF needs tifffile: pip install peeropt[dem]") from None
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            tags = {t.code: t.value for t in page.tags.values()}
            data = page.asarray()
    except Exception as exc:  # noqa: BLE001 - report any decoder failure with the file name
        raise DemError(f"{path}: unreadable TIFF ({exc})") from exc
    data = np.asarray(data)
    if data.ndim == 3 and 1 in (data.shape[0], data.shape[-1]):  # one sample per pixel, planar or not
        data = data.reshape(data.shape[1:] if data.shape[0] == 1 else data.shape[:-1])
    if data.ndim != 2:
        raise DemError(f"{path}: expected one band of heights, got an image of shape {np.shape(data)}")
    heights = data.astype(np.float64)
    if _NODATA in tags:
        try:
            nodata = float(str(tags[_NODATA]).strip("\x00 "))
        except ValueError:
            raise DemError(f"{path}: unreadable GDAL nodata value {tags[_NODATA]!r}") from None
        heights[heights == nodata] = np.nan
    origin, spacing = _geotiff_grid(path, tags)
    return heights, origin, spacing


def _geotiff_grid(path: Path, tags: dict):
    """(origin of pixel centre (0, 0), spacing (dx, dy)) from the geo tags."""
    keys = tags.get(_GEOKEYS, ())
    point = any(keys[i] == _RASTER_TYPE_KEY and keys[i + 3] == _PIXEL_IS_POINT for i in range(4, len(keys) - 3, 4))
    centre = 0.0 if point else 0.5  # raster coordinate of pixel (0, 0)'s centre
    if _PIXEL_SCALE in tags and _TIEPOINT in tags:
        scale, tie = tags[_PIXEL_SCALE], tags[_TIEPOINT]
        if len(scale) < 2 or len(tie) < 6:
            raise DemError(f"{path}: ModelPixelScaleTag needs (Sx, Sy, Sz) and ModelTiepointTag (I, J, K, X, Y, Z)")
        sx, sy = float(scale[0]), float(scale[1])
        i, j, x, y = (float(tie[k]) for k in (0, 1, 3, 4))
        return (x + (centre - i) * sx, y - (centre - j) * sy), (sx, -sy)
    if _TRANSFORM in tags:
        m = np.asarray(tags[_TRANSFORM], np.float64).reshape(4, 4)
        if m[0, 1] != 0 or m[1, 0] != 0:
            raise DemError(f"{path}: a rotated or sheared ModelTransformationTag is not supported")
        return (m[0, 3] + centre * m[0, 0], m[1, 3] + centre * m[1, 1]), (m[0, 0], m[1, 1])
    raise DemError(f"{path}: not a GeoTIFF: no ModelPixelScaleTag + ModelTiepointTag (or ModelTransformationTag) "
                   "places the heights")


def _read_png(path: Path):
    sidecar = path.with_suffix(".json")
    if not sidecar.is_file():
        raise DemError(f"{path}: a PNG DEM needs the JSON sidecar {sidecar} with keys {', '.join(SIDECAR_KEYS)}")
    try:
        meta = json.loads(sidecar.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DemError(f"{sidecar}: not a readable JSON sidecar ({exc})") from exc
    if not isinstance(meta, dict):
        raise DemError(f"{sidecar}: expected an object with keys {', '.join(SIDECAR_KEYS)}")
    missing = [k for k in SIDECAR_KEYS if k not in meta]
    unknown = sorted(set(meta) - set(SIDECAR_KEYS))
    if missing or unknown:
        raise DemError(f"{sidecar}: " + "; ".join(
            ([f"missing key(s) {', '.join(missing)}"] if missing else []) + ([f"unknown key(s) {', '.join(unknown)}"]
                                                                             if unknown else [])))
    vals = {}
    for k in SIDECAR_KEYS:
        v = meta[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DemError(f"{sidecar}: {k} must be a finite number, got {v!r}")
        vals[k] = float(v)
    if vals["pixel_size"] <= 0:
        raise DemError(f"{sidecar}: pixel_size must be positive (m), got {vals['pixel_size']}")
    try:
        img = read_image(path)
    except PeeroptError as exc:
        raise DemError(str(exc)) from None
    if img.shape[2] != 1 or img.dtype not in (np.uint8, np.uint16):
        raise DemError(f"{path}: a PNG DEM is one 8- or 16-bit grey band, got {img.shape[2]} band(s) of {img.dtype}")
    top = 255.0 if img.dtype == np.uint8 else 65535.0
    lo, hi = vals["height_min"], vals["height_max"]
    heights = lo + (hi - lo) * img[..., 0].astype(np.float64) / top
    return heights, (vals["origin_x"], vals["origin_y"]), (vals["pixel_size"], vals["pixel_size"])
