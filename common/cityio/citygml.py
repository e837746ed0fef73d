"""CityGML 2.0 buildings -> :class:`common.cityio.CityRaster` (being written)."""

from __future__ import annotations

from pathlib import Path

from common.cityio import CityImportError, CityRaster


def load_citygml(path: str | Path, *, res: float = 1.0, allow_no_crs: bool = False) -> CityRaster:
    raise CityImportError(f"{path}: the CityGML importer is not written yet")
