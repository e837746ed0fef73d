"""Real priors: read a GeoTIFF DSM or height-above-ground raster into a height map, and write one.

Reading and writing use rasterio (GDAL): the georeference is the raster's affine transform, its CRS
and no-data value as GDAL reads them (a "pixel is point" raster is shifted to pixel-is-area by GDAL).
Rotated or sheared rasters and non-square pixels are not supported.

A GeoTIFF's first row is usually its northern edge; the returned map follows the project's grid
convention (docs/CONTRACTS.md): rows grow with y (north), cell ``(r, c)`` centred at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)``, so a north-up raster's rows are flipped and
``origin`` is the south-west corner in the raster's projected coordinates (e.g. UTM metres). No-data
becomes NaN.

The CRS travels with the map as text (:func:`crs_string`: ``EPSG:<code>``, else WKT), the form the
wire's ``crs`` field takes (proto/README.md, "Georeferenced maps"); :func:`check_metric_crs` refuses a
CRS whose horizontal axes are not metres (the grid's cell size is metres).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from pyproj import CRS as PyprojCRS
from rasterio.crs import CRS
from rasterio.errors import NotGeoreferencedWarning
from rasterio.transform import Affine


@dataclass
class GeoHeightMap:
    heights: np.ndarray
    """float32 (H, W) metres, NaN where the raster has no data; rows grow north."""
    origin: tuple[float, float]
    """(x0, y0): south-west corner in the raster's coordinates (metres)."""
    res: float
    """Metres per cell (square cells)."""
    crs: str = ""
    """The raster's CRS as ``EPSG:<code>`` when it has one, else its WKT; empty if absent."""
    nodata: float | None = None


def crs_string(crs: CRS | PyprojCRS | None) -> str:
    """``EPSG:<code>`` for a CRS (rasterio's or pyproj's) with an EPSG code, else its WKT; empty for none."""
    if crs is None:
        return ""
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg is not None else crs.to_wkt()


def check_metric_crs(crs: str) -> None:
    """Raise ValueError unless ``crs`` (``EPSG:<code>``, WKT, ...; "" = none, accepted) is a CRS whose
    horizontal axes are metres: a projected CRS such as UTM, not a geographic (degrees) or foot one."""
    if not crs:
        return
    try:
        c = PyprojCRS.from_user_input(crs)
    except Exception as e:  # pyproj.exceptions.CRSError, and whatever PROJ raises on odd input
        raise ValueError(f"CRS {crs[:60]!r} is not understood: {e}") from None
    horizontal = c.sub_crs_list[0] if c.is_compound and c.sub_crs_list else c
    name = horizontal.name or crs[:60]
    if horizontal.is_geographic:
        raise ValueError(
            f"CRS {name!r} is geographic (degrees); the map grid is in metres: reproject to a projected "
            "CRS first (e.g. gdalwarp -t_srs EPSG:326<zone>)"
        )
    units = {a.unit_name for a in horizontal.axis_info if a.direction.lower() in ("east", "north")}
    if not units or not units <= {"metre", "meter"}:
        raise ValueError(f"CRS {name!r} has horizontal units {sorted(units)}, not metres: reproject it first")


def grid_of(
    transform: Affine, n_rows: int, path: str | Path = "raster"
) -> tuple[tuple[float, float], float, bool]:
    """``(origin, res, flip)`` of a raster with ``transform`` and ``n_rows`` rows in the project's grid
    convention: ``origin`` the south-west corner, ``flip`` whether the rows must be reversed (a
    north-up raster). Raises ValueError for rotated/sheared transforms and non-square pixels."""
    if transform.b != 0 or transform.d != 0:
        raise ValueError(
            f"{path}: rotated or sheared rasters are not supported (transform {tuple(transform)[:6]})"
        )
    sx, sy = float(transform.a), float(transform.e)
    if sx <= 0:
        raise ValueError(f"{path}: columns must grow east (pixel width {sx})")
    if abs(sx - abs(sy)) > 1e-9 * sx:
        raise ValueError(f"{path}: non-square pixels ({sx} x {abs(sy)}) are not supported")
    x0 = float(transform.c)
    if sy < 0:  # north-up: the first row is the northern edge
        return (x0, float(transform.f) + n_rows * sy), sx, True
    return (x0, float(transform.f)), sx, False


def read_geotiff(path: str, subtract_min: bool = False) -> GeoHeightMap:
    """Read band 1 of a GeoTIFF as a height map (see the module doc for the conventions).

    ``subtract_min`` shifts heights so that the lowest valid cell is 0 (for a DSM without a DTM).
    Raises ValueError for a TIFF without a georeference.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(path) as ds:
            transform, crs, nodata = ds.transform, ds.crs, ds.nodata
            if transform.is_identity and crs is None and not ds.gcps[0]:
                raise ValueError(f"{path}: not a GeoTIFF (no georeference: no transform, CRS or tie points)")
            data = ds.read(1, masked=False)
    origin, res, flip = grid_of(transform, data.shape[0], path)
    h = data.astype(np.float32)
    if nodata is not None and np.isfinite(nodata):
        h[data == nodata] = np.nan
    h[~np.isfinite(h)] = np.nan
    if flip:
        h = h[::-1]
    h = np.ascontiguousarray(h)
    if subtract_min and np.isfinite(h).any():
        h = h - np.nanmin(h)
    return GeoHeightMap(heights=h, origin=origin, res=res, crs=crs_string(crs), nodata=nodata)


def write_geotiff(
    path: str | Path,
    heights: np.ndarray,
    origin: tuple[float, float],
    res: float,
    crs: str | None = None,
    confidence: np.ndarray | None = None,
) -> None:
    """Write a height map (rows growing north, ``origin`` its south-west corner) as a float32 north-up
    GeoTIFF with NaN no-data that :func:`read_geotiff` reads back; ``crs`` (``EPSG:<code>``, WKT or
    anything rasterio's ``CRS.from_user_input`` takes) is written when given.

    Band 1 is ``heights`` (metres, described ``height``); with ``confidence`` (float (H, W) in [0, 1],
    same shape) band 2 holds it (described ``confidence``). Bounds: ``origin`` to
    ``origin + (W, H) * res``."""
    h = np.asarray(heights)
    if h.ndim != 2:
        raise ValueError(f"heights must be 2D, got shape {h.shape}")
    bands = [np.ascontiguousarray(h[::-1], dtype=np.float32)]
    names = ["height"]
    if confidence is not None:
        conf = np.asarray(confidence)
        if conf.shape != h.shape:
            raise ValueError(f"confidence shape {conf.shape} != heights {h.shape}")
        bands.append(np.ascontiguousarray(conf[::-1], dtype=np.float32))
        names.append("confidence")
    img = bands[0]
    top = origin[1] + h.shape[0] * res
    transform = Affine(float(res), 0.0, float(origin[0]), 0.0, -float(res), float(top))
    profile = dict(
        driver="GTiff",
        height=img.shape[0],
        width=img.shape[1],
        count=len(bands),
        dtype="float32",
        transform=transform,
        nodata=float("nan"),
        crs=CRS.from_user_input(crs) if crs else None,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(str(path), "w", **profile) as ds:
            for i, (band, name) in enumerate(zip(bands, names), start=1):
                ds.write(band, i)
                ds.set_band_description(i, name)
