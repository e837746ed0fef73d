"""GeoTIFF height rasters (HAG, or DSM with DTM) and footprints -> :class:`common.cityio.CityRaster`
(being written)."""

from __future__ import annotations

from pathlib import Path

from common.cityio import CityImportError, CityRaster


def load_raster(
    path: str | Path,
    *,
    dtm: str | Path | None = None,
    footprints: str | Path | None = None,
    res: float | None = None,
    allow_no_crs: bool = False,
) -> CityRaster:
    raise CityImportError(f"{path}: the raster importer is not written yet")
