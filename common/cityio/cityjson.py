"""CityJSON -> :class:`common.cityio.CityRaster` (being written)."""

from __future__ import annotations

from pathlib import Path

from common.cityio import CityImportError, CityRaster


def load_cityjson(path: str | Path, *, res: float = 1.0, allow_no_crs: bool = False) -> CityRaster:
    raise CityImportError(f"{path}: the CityJSON importer is not written yet")
