"""Real cities in, as the project uses them: a height-above-ground raster with building and vegetation
labels (:class:`CityRaster`), from the files users have.

:func:`load_city` picks the importer by the file's kind:

* LAS / LAZ point clouds (``.las``, ``.laz``): :mod:`common.cityio.las`;
* CityJSON (``.json``, ``.city.json``): :mod:`common.cityio.cityjson`;
* CityGML 2.0 buildings (``.gml``, ``.xml``, or a folder of them): :mod:`common.cityio.citygml`;
* GeoTIFF rasters (``.tif``, ``.tiff``): a height-above-ground raster, or a DSM with its DTM
  (``dtm=``), with an optional building footprint file (``footprints=``, GeoJSON):
  :mod:`common.cityio.rasters`.

Grid convention (docs/CONTRACTS.md, "Units and frames"): rows grow north, cell ``(r, c)`` is centred at
``(x0 + (c + 0.5) * res, y0 + (r + 0.5) * res)`` with ``origin = (x0, y0)`` the south-west corner in
the source's projected CRS (metres; a source in feet or degrees is converted). Heights are metres
above ground, NaN where there is no data.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

GROUND, BUILDING, VEGETATION, WATER = 0, 1, 2, 3
"""Values of :attr:`CityRaster.labels`."""


class CityImportError(ValueError):
    """A city file cannot be imported: the message names the file and what is wrong with it (no CRS,
    empty, no ground, an unknown kind)."""


@dataclass
class CityRaster:
    """A real city on a north-up metric grid (see the module docstring for the convention)."""

    hag: np.ndarray
    """float32 (H, W) height above ground, metres; NaN where the source has no data."""
    labels: np.ndarray
    """uint8 (H, W): :data:`GROUND`, :data:`BUILDING`, :data:`VEGETATION` or :data:`WATER`."""
    building_id: np.ndarray
    """int32 (H, W): 0 outside buildings, else the building's instance 1..n (one per building or
    footprint where the source has them, else per connected part)."""
    origin: tuple[float, float]
    """(x0, y0): the south-west corner, metres in :attr:`crs`."""
    res: float
    """Cell side, metres."""
    crs: str = ""
    """The projected CRS as ``EPSG:<code>`` when it has one, else its WKT; empty when the source has none
    and the caller accepted that (``allow_no_crs``)."""
    sources: list[str] = field(default_factory=list)
    """The files it was made from."""
    notes: list[str] = field(default_factory=list)
    """What the importer decided that a user should know (a unit converted, a class missing)."""

    def __post_init__(self) -> None:
        self.hag = np.asarray(self.hag, dtype=np.float32)
        self.labels = np.asarray(self.labels, dtype=np.uint8)
        self.building_id = np.asarray(self.building_id, dtype=np.int32)
        if (
            self.hag.ndim != 2
            or self.hag.shape != self.labels.shape
            or self.hag.shape != self.building_id.shape
        ):
            raise CityImportError(
                f"hag {self.hag.shape}, labels {self.labels.shape} and building_id {self.building_id.shape} "
                "must be the same 2D shape"
            )
        if min(self.hag.shape) < 1 or not np.isfinite(self.hag).any():
            raise CityImportError(f"{self.sources or 'city'}: no cell with a height")
        if not (np.isfinite(self.res) and self.res > 0):
            raise CityImportError(f"res must be > 0, got {self.res}")
        self.origin = (float(self.origin[0]), float(self.origin[1]))
        self.res = float(self.res)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.hag.shape[0]), int(self.hag.shape[1])


KINDS = {
    ".las": "las",
    ".laz": "las",
    ".json": "cityjson",
    ".gml": "citygml",
    ".xml": "citygml",
    ".tif": "raster",
    ".tiff": "raster",
}
"""File suffix -> importer kind (a folder: the kind of the files in it)."""

FOLDER_KINDS = ("las", "citygml")
"""Kinds read from a folder of files (LAS/LAZ tiles, CityGML tiles)."""


def kind_of(path: str | Path) -> str:
    """The importer kind of ``path`` (:data:`KINDS`; a folder: that of its files, LAS/LAZ tiles or
    CityGML ones, :data:`FOLDER_KINDS`), or raise :class:`CityImportError`."""
    p = Path(path)
    if p.is_dir():
        kinds = {KINDS.get(f.suffix.lower()) for f in p.iterdir() if f.is_file()} & set(FOLDER_KINDS)
        if len(kinds) != 1:
            found = "none" if not kinds else " and ".join(sorted(kinds))
            raise CityImportError(
                f"{p}: a folder must hold LAS/LAZ or CityGML tiles of one kind (found {found})"
            )
        return kinds.pop()
    kind = KINDS.get(p.suffix.lower())
    if kind is None:
        raise CityImportError(f"{p}: unknown city file kind {p.suffix!r}; known: {sorted(KINDS)} or a folder")
    return kind
