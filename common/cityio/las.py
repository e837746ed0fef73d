"""LAS / LAZ point clouds -> :class:`common.cityio.CityRaster` (being written)."""

from __future__ import annotations

from pathlib import Path

from common.cityio import CityImportError, CityRaster


def load_las(
    path: str | Path, *, res: float = 1.0, footprints: str | Path | None = None, allow_no_crs: bool = False
) -> CityRaster:
    raise CityImportError(f"{path}: the LAS/LAZ importer is not written yet")
