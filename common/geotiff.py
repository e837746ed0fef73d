"""Real priors: read a GeoTIFF DSM or height-above-ground raster into a height map, and make it a City.

Reading uses tifffile only. Georeferencing comes from the GeoTIFF tags ``ModelPixelScaleTag``
(33550: metres per pixel) and ``ModelTiepointTag`` (33922: raster point ``(i, j)`` <-> model point
``(X, Y)``), the raster type from the GeoKey ``GTRasterTypeGeoKey`` (1025: 1 = pixel is area, 2 = pixel
is point) and no-data from ``GDAL_NODATA`` (42113). Rotated rasters (``ModelTransformationTag``) are
not supported.

A GeoTIFF's first row is its northern edge; the returned map follows the project's grid convention
(docs/CONTRACTS.md): rows grow with y (north), cell ``(r, c)`` centred at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``, so the rows are flipped and ``origin`` is the
south-west corner in the raster's projected coordinates (e.g. UTM metres). No-data becomes NaN.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tifffile


@dataclass
class GeoHeightMap:
    heights: np.ndarray
    """float32 (H, W) metres, NaN where the raster has no data; rows grow north."""
    origin: tuple[float, float]
    """(x0, y0): south-west corner in the raster's coordinates (metres)."""
    res: float
    """Metres per cell (square cells)."""
    crs: str = ""
    """The GeoTIFF's citation (e.g. 'NAD83 / UTM zone 18N'), empty if absent."""
    nodata: float | None = None


def read_geotiff(path: str, subtract_min: bool = False) -> GeoHeightMap:
    """Read band 1 of a GeoTIFF as a height map (see the module doc for the conventions).

    ``subtract_min`` shifts heights so that the lowest valid cell is 0 (for a DSM without a DTM).
    """
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        data = page.asarray()
        tags = page.tags
        scale = tags.get("ModelPixelScaleTag")
        tie = tags.get("ModelTiepointTag")
        if scale is None or tie is None:
            raise ValueError(f"{path}: not a GeoTIFF (no ModelPixelScaleTag / ModelTiepointTag)")
        if tags.get("ModelTransformationTag") is not None:
            raise ValueError(f"{path}: rotated rasters (ModelTransformationTag) are not supported")
        sx, sy = float(scale.value[0]), float(scale.value[1])
        i, j, _, X, Y, _ = (float(v) for v in tie.value[:6])
        nd_tag = tags.get("GDAL_NODATA")
        nodata = float(str(nd_tag.value).strip("\x00 ")) if nd_tag is not None else None
        raster_type = 1
        gk = tags.get("GeoKeyDirectoryTag")
        if gk is not None:
            v = list(gk.value)
            for k in range(4, len(v) - 3, 4):
                if v[k] == 1025 and v[k + 1] == 0:
                    raster_type = int(v[k + 3])
        crs = ""
        ga = tags.get("GeoAsciiParamsTag")
        if ga is not None:
            crs = str(ga.value).split("|")[0]
    if abs(sx - sy) > 1e-9 * max(sx, sy):
        raise ValueError(f"{path}: non-square pixels ({sx} x {sy}) are not supported")
    if data.ndim == 3:
        data = data[..., 0] if data.shape[-1] < data.shape[0] else data[0]
    h = data.astype(np.float32)
    if nodata is not None:
        h[h == np.float32(nodata)] = np.nan
    h[~np.isfinite(h)] = np.nan
    if raster_type == 2:  # pixel is point: the tiepoint is a pixel centre
        i, j = i - 0.5, j - 0.5
    n_rows = h.shape[0]
    x0 = X - i * sx
    y_top = Y + j * sy
    y0 = y_top - n_rows * sy
    h = np.ascontiguousarray(h[::-1])
    if subtract_min and np.isfinite(h).any():
        h = h - np.nanmin(h)
    return GeoHeightMap(heights=h, origin=(float(x0), float(y0)), res=sx, crs=crs, nodata=nodata)


def write_geotiff(path: str | Path, heights: np.ndarray, origin: tuple[float, float], res: float) -> None:
    """Write a height map (rows growing north, ``origin`` its south-west corner) as a float32 GeoTIFF
    that :func:`read_geotiff` reads back: north-up (rows flipped), ModelPixelScale and ModelTiepoint
    tags, NaN no-data."""
    h = np.asarray(heights)
    img = np.ascontiguousarray(h[::-1], dtype=np.float32)
    top = origin[1] + h.shape[0] * res
    extratags = [
        (33550, "d", 3, (res, res, 0.0), False),  # ModelPixelScaleTag
        (33922, "d", 6, (0.0, 0.0, 0.0, origin[0], top, 0.0), False),  # ModelTiepointTag
        (42113, "s", 0, "nan", False),  # GDAL_NODATA
    ]
    tifffile.imwrite(str(path), img, extratags=extratags)
