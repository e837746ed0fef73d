"""One entry for every city file: :func:`load_city` picks the importer by the file's kind
(:func:`common.cityio.kind_of`)."""

from __future__ import annotations

from pathlib import Path

from common.cityio import CityRaster, kind_of
from common.cityio.citygml import load_citygml
from common.cityio.cityjson import load_cityjson
from common.cityio.las import load_las
from common.cityio.rasters import load_raster


def load_city(
    path: str | Path,
    *,
    res: float | None = None,
    dtm: str | Path | None = None,
    footprints: str | Path | None = None,
    allow_no_crs: bool = False,
) -> CityRaster:
    """The city in ``path`` (a LAS/LAZ, CityJSON, CityGML file or folder, or a GeoTIFF).

    Args:
        res: cell side in metres of the result (default: a raster's own; 1 m for point clouds and 3D
            models).
        dtm: for a DSM GeoTIFF, its terrain model (height above ground = DSM - DTM).
        footprints: building footprints (GeoJSON) for a raster or a point cloud: the cells inside a
            footprint are buildings, one instance per footprint.
        allow_no_crs: import a source without a CRS (its coordinates taken as metres) instead of
            refusing it.
    """
    kind = kind_of(path)
    if kind == "las":
        return load_las(path, res=res or 1.0, footprints=footprints, allow_no_crs=allow_no_crs)
    if kind == "cityjson":
        return load_cityjson(path, res=res or 1.0, allow_no_crs=allow_no_crs)
    if kind == "citygml":
        return load_citygml(path, res=res or 1.0, allow_no_crs=allow_no_crs)
    return load_raster(path, dtm=dtm, footprints=footprints, res=res, allow_no_crs=allow_no_crs)
