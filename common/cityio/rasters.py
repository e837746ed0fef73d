"""GeoTIFF height rasters (a height-above-ground raster, or a DSM with its DTM) and building footprints
-> :class:`common.cityio.CityRaster`.

* Reading: rasterio (CRS, affine transform, no-data). North-up rasters are flipped to the project's
  rows-grow-north grid (:func:`common.geotiff.grid_of`); rotated or sheared ones are refused.
* ``dtm=``: height above ground = DSM - DTM. A DTM on another grid (shape, transform or CRS) is
  resampled onto the DSM's grid with rasterio, bilinear (terrain is smooth); a note says so.
* ``res=``: resampled with rasterio's ``max`` when coarser (the highest height in a cell: an obstacle
  is never lowered) and ``nearest`` when finer.
* ``footprints=`` (GeoJSON; its ``crs`` member, else WGS84 lon/lat per RFC 7946) reprojected to the
  raster's CRS and burnt in with ``rasterio.features.rasterize``: cells inside a footprint are
  buildings, one instance per footprint; outside, cells at least
  :data:`common.cityio.labels.VEGETATION_MIN_M` high are vegetation. Without footprints the label rule
  of :mod:`common.cityio.labels` decides.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import rasterio
import rasterio.features
import rasterio.warp
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.errors import NotGeoreferencedWarning
from rasterio.transform import Affine

from common.cityio import BUILDING, GROUND, VEGETATION, CityImportError, CityRaster
from common.cityio.labels import VEGETATION_MIN_M, label_heights
from common.geotiff import crs_string, grid_of

GROUND_NEAR_M = 0.5
"""A height-above-ground raster has cells within this of 0 m (its streets and yards)."""
GROUND_MIN_SHARE = 0.01
"""... at least this share of its valid cells; otherwise it looks like a DSM (heights above sea level)."""


def _read(path: str | Path) -> tuple[np.ndarray, Affine, CRS | None]:
    """float32 band 1 as stored (NaN no-data), its transform and CRS."""
    p = Path(path)
    if not p.exists():
        raise CityImportError(f"{p}: no such file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(p) as ds:
                if ds.width == 0 or ds.height == 0 or ds.count == 0:
                    raise CityImportError(f"{p}: empty raster ({ds.width} x {ds.height}, {ds.count} bands)")
                data = ds.read(1)
                nodata, transform, crs = ds.nodata, ds.transform, ds.crs
    except rasterio.errors.RasterioIOError as e:
        raise CityImportError(f"{p}: not a readable raster ({e})") from e
    h = data.astype(np.float32)
    if nodata is not None and np.isfinite(nodata):
        h[data == nodata] = np.nan
    h[~np.isfinite(h)] = np.nan
    if not np.isfinite(h).any():
        raise CityImportError(f"{p}: every cell is no-data ({nodata})")
    try:
        grid_of(transform, h.shape[0], p)
    except ValueError as e:
        raise CityImportError(str(e)) from e
    return h, transform, crs


def _warp(
    src: np.ndarray, src_t: Affine, src_crs, dst_shape, dst_t: Affine, dst_crs, how: Resampling
) -> np.ndarray:
    dst = np.full(dst_shape, np.nan, np.float32)
    rasterio.warp.reproject(
        src,
        dst,
        src_transform=src_t,
        src_crs=src_crs,
        dst_transform=dst_t,
        dst_crs=dst_crs,
        src_nodata=np.nan,
        dst_nodata=np.nan,
        resampling=how,
    )
    return dst


def footprint_ids(
    path: str | Path, crs: CRS | str | None, transform: Affine, shape: tuple[int, int]
) -> tuple[np.ndarray, str]:
    """int32 ``shape`` (rows as stored by ``transform``): 0 outside footprints, else the footprint's
    number 1..n in the GeoJSON ``path``; and a note on the reprojection done (empty if none)."""
    p = Path(path)
    try:
        fc = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise CityImportError(f"{p}: not a readable GeoJSON file ({e})") from e
    feats = fc.get("features", []) if fc.get("type") == "FeatureCollection" else [fc]
    geoms = [f.get("geometry") for f in feats if f.get("geometry")]
    if not geoms:
        raise CityImportError(f"{p}: no footprint geometry")
    src = (fc.get("crs") or {}).get("properties", {}).get("name") or "OGC:CRS84"
    note = ""
    if crs is not None and CRS.from_user_input(src) != CRS.from_user_input(crs):
        geoms = [rasterio.warp.transform_geom(src, crs, g) for g in geoms]
        note = f"footprints reprojected from {src} to {crs_string(CRS.from_user_input(crs))}"
    ids = rasterio.features.rasterize(
        [(g, i + 1) for i, g in enumerate(geoms)], out_shape=shape, transform=transform, fill=0, dtype="int32"
    )
    return ids, note


def load_raster(
    path: str | Path,
    *,
    dtm: str | Path | None = None,
    footprints: str | Path | None = None,
    res: float | None = None,
    allow_no_crs: bool = False,
) -> CityRaster:
    """The city in a GeoTIFF (module doc): ``path`` is a height-above-ground raster, or a DSM when
    ``dtm`` is given. ``res`` (metres) resamples; ``footprints`` (GeoJSON) gives the buildings.

    Raises :class:`CityImportError` for a raster without CRS (unless ``allow_no_crs``), an empty or
    all-no-data raster, a rotated one, and a height-above-ground raster without ground (a DSM).
    """
    p = Path(path)
    h, transform, crs = _read(p)
    notes: list[str] = []
    sources = [str(p)]
    if crs is None and not allow_no_crs:
        raise CityImportError(
            f"{p}: the raster has no CRS (pass allow_no_crs=True to take its coordinates as metres)"
        )
    if crs is not None and not crs.is_projected:
        raise CityImportError(
            f"{p}: CRS {crs_string(crs)} is not projected (reproject it to metres, e.g. UTM)"
        )
    if crs is not None and crs.linear_units_factor[1] != 1.0:
        raise CityImportError(f"{p}: CRS units are {crs.linear_units_factor[0]}, not metres (reproject it)")
    if dtm is not None:
        t, t_transform, t_crs = _read(dtm)
        sources.append(str(dtm))
        if t.shape == h.shape and t_transform.almost_equals(transform) and t_crs == crs:
            notes.append(f"height above ground = DSM - DTM ({Path(dtm).name}, same grid)")
        else:
            t = _warp(t, t_transform, t_crs or crs, h.shape, transform, crs or t_crs, Resampling.bilinear)
            notes.append(f"DTM {Path(dtm).name} resampled (bilinear) onto the DSM grid")
        h = np.maximum(h - t, 0.0)  # below the terrain model: ground (NaN stays NaN)
        if not np.isfinite(h).any():
            raise CityImportError(f"{p}: the DSM and DTM {dtm} do not overlap")
    else:
        valid = h[np.isfinite(h)]
        if (np.abs(valid) <= GROUND_NEAR_M).mean() < GROUND_MIN_SHARE:
            raise CityImportError(
                f"{p}: no ground: fewer than {GROUND_MIN_SHARE:.0%} of the cells are "
                f"within {GROUND_NEAR_M} m of 0 "
                f"(heights {valid.min():.1f}..{valid.max():.1f} m); it looks like a DSM: pass dtm="
            )
    native = abs(transform.a)
    if res is not None and abs(res - native) > 1e-9 * native:
        if not res > 0:
            raise CityImportError(f"res must be > 0, got {res}")
        left, top = transform.c, transform.f
        H, W = h.shape
        width_m, height_m = W * native, H * native
        shape = (max(1, int(round(height_m / res))), max(1, int(round(width_m / res))))
        new_t = Affine(res, 0.0, left, 0.0, -res if transform.e < 0 else res, top)
        how = Resampling.max if res > native else Resampling.nearest
        h = _warp(h, transform, crs, shape, new_t, crs, how)
        transform = new_t
        notes.append(f"resampled from {native:g} m to {res:g} m ({how.name}: obstacles keep their top)")
    origin, cell, flip = grid_of(transform, h.shape[0], p)
    if footprints is not None:
        ids, note = footprint_ids(footprints, crs, transform, h.shape)
        sources.append(str(footprints))
        if note:
            notes.append(note)
    h = h[::-1] if flip else h
    hz = np.nan_to_num(h, nan=0.0)
    if footprints is not None:
        ids = ids[::-1] if flip else ids
        labels = np.where(hz >= VEGETATION_MIN_M, VEGETATION, GROUND).astype(np.uint8)
        labels[ids > 0] = BUILDING
        _, dense = np.unique(np.r_[0, ids.ravel()], return_inverse=True)
        building_id = dense[1:].reshape(ids.shape)
        notes.append(f"{int(building_id.max())} buildings from footprints; other high cells vegetation")
    else:
        labels, building_id = label_heights(h, cell)
        notes.append("labels from the height rule (common.cityio.labels)")
    return CityRaster(
        hag=np.ascontiguousarray(h, dtype=np.float32),
        labels=np.ascontiguousarray(labels),
        building_id=np.ascontiguousarray(building_id),
        origin=origin,
        res=cell,
        crs=crs_string(crs),
        sources=sources,
        notes=notes,
    )
