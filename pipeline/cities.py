"""The user's cities on the command line: ``--city NAME=PATH`` and how the file is imported.

Every tool that flies or renders cities (``pipeline.navigate``, ``vgf-sim city / preview / dataset``)
takes a city file by path: any file or folder :func:`common.cityio.load_city` reads (LAS/LAZ, CityJSON,
CityGML, a height-above-ground or DSM GeoTIFF). :func:`register_cities` registers each as the external
style NAME (:func:`sim.city.register_external`), which ``--styles`` / the dataset splits may then name;
:class:`CityLoad` holds the import options (``--city-load.res``, ``--city-load.dtm``, ...).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from sim import city as simcity


@dataclass
class CityLoad:
    """How a city file given by path is imported (:func:`common.cityio.load_city`); the same for every
    ``--city`` of one command."""

    res: float | None = None
    """Cell side of the city's map, metres (default: a raster's own; 1 m for point clouds and 3D models)."""
    dtm: str | None = None
    """For a DSM GeoTIFF: its terrain model GeoTIFF (height above ground = DSM - DTM)."""
    footprints: str | None = None
    """Building footprints (GeoJSON) for a raster or a point cloud: one building per footprint."""
    allow_no_crs: bool = False
    """Import a source without a CRS (its coordinates taken as metres) instead of refusing it."""

    def __post_init__(self) -> None:
        if self.res is not None and not self.res > 0:
            raise ValueError(f"CityLoad.res must be > 0 metres, got {self.res}")

    def options(self) -> dict:
        """The keyword arguments of :func:`sim.city.register_external`."""
        return {
            "res": self.res,
            "dtm": self.dtm,
            "footprints": self.footprints,
            "allow_no_crs": self.allow_no_crs,
        }


def parse_city(item: str) -> tuple[str, str]:
    """``NAME=PATH`` -> ``(NAME, PATH)``; :class:`ValueError` naming the item otherwise."""
    name, sep, path = str(item).partition("=")
    if not sep or not name or not path:
        raise ValueError(f"a city is NAME=PATH (e.g. mytown=scan.laz), got {item!r}")
    return name, path


def style_name(path: str) -> str:
    """An external style name for a city file given without one (its file name without the suffixes)."""
    stem = os.path.basename(os.path.normpath(str(path))).split(".")[0]
    return re.sub(r"[^A-Za-z0-9_.-]", "_", stem).lstrip("_.-") or "city"


def register_cities(items: list[str], load: CityLoad | None = None) -> dict[str, dict]:
    """Register every ``NAME=PATH`` of ``items`` as an external style (:func:`sim.city.register_external`
    with ``load``'s options). A name already registered with the same file and options is kept as it is
    (no second checksum: worker processes call this for every task). Returns name -> entry."""
    opts = (load or CityLoad()).options()
    out = {}
    for item in items:
        name, path = parse_city(item)
        e = simcity.EXTERNAL_STYLES.get(name)
        if e is None or e["path"] != os.path.abspath(os.path.expanduser(path)) or e["options"] != _abs(opts):
            e = simcity.register_external(name, path, **opts)
        out[name] = e
    return out


def _abs(opts: dict) -> dict:
    """``opts`` as :func:`sim.city.register_external` stores them (absolute paths, float res)."""
    o = dict(opts)
    for k in ("dtm", "footprints"):
        o[k] = None if o[k] is None else os.path.abspath(os.path.expanduser(str(o[k])))
    o["res"] = None if o["res"] is None else float(o["res"])
    o["allow_no_crs"] = bool(o["allow_no_crs"])
    return o


def describe(name: str) -> dict:
    """What a manifest or a run records of the external style ``name``: kind, path, sha256, the import
    options, and the imported city's resolution (``map_res``, metres), shape, CRS, sources and notes
    (imports it once per process: :func:`sim.city.external_source`)."""
    e = simcity.EXTERNAL_STYLES[name]
    src = simcity.external_source(name)
    return {
        "kind": e["kind"],
        "path": e["path"],
        "sha256": e["sha256"],
        "options": dict(e["options"]),
        "map_res": float(src.res),
        "shape": list(src.shape),
        "crs": src.crs,
        "sources": list(src.sources or [e["path"]]),
        "notes": list(src.notes),
    }
