"""Procedural cities: seeded height fields with semantic and instance layers (the public entry).

:func:`generate` builds a :class:`City` of a style (:data:`STYLES`) or of a registered external
raster (:func:`register_external`). Everything the rest of the repository uses is importable from
here (re-exported once, in this module); the code lives in:

- :mod:`sim.scene`: the :class:`City` type, semantic classes, materials, resolutions, :func:`height_stats`
- :mod:`sim.styles`: :class:`StyleParams` per outdoor style (:data:`STYLE_PARAMS`) and the split
- :mod:`sim.canvas`: the layers under construction, shared by the generators
- :mod:`sim.outdoor`, :mod:`sim.indoor`: the procedural generators
- :mod:`sim.realcity`: a :class:`City` from a user's city (any file :func:`common.cityio.load_city`
  reads) or a plain height raster

A :class:`City` is a fine 2.5D height field (the render resolution, 0.5 m outdoors by default) with
a semantic layer (road, building, tree, ...), an instance layer (one id per building, 0 for the rest)
and per-building colours and materials. :meth:`City.height_map` max-pools it to the navigation map
(2.0 m outdoors by default), which is the "true map" the mapper and the planner work on.
"""

from __future__ import annotations

import hashlib
import os
import re

from common.cityio import CityRaster, kind_of
from sim.indoor import generate_indoor
from sim.outdoor import generate_outdoor
from sim.realcity import (
    MIN_SIDE_M,
    city_from_geotiff,
    city_from_height_map,
    city_from_raster,
    read_city,
)
from sim.scene import (
    BLOCK,
    BRICK,
    BUILDING,
    CONCRETE,
    FACADE_PALETTES,
    FLOOR,
    FURNITURE,
    GLASS,
    GROUND,
    HILL,
    INDOOR_CEILING_M,
    INDOOR_NAV_RES,
    INDOOR_RENDER_RES,
    INDOOR_SIZE_M,
    LIGHT,
    MARKING,
    OUTDOOR_NAV_RES,
    OUTDOOR_RENDER_RES,
    OUTDOOR_SIZE_M,
    PARK,
    PLASTER,
    PLAZA,
    ROAD,
    SEMANTIC_NAMES,
    SIDEWALK,
    SUPER_BLOCK,
    TREE,
    WALL,
    WATER,
    City,
    height_stats,
)
from sim.styles import (
    INDOOR_FAMILIES,
    INDOOR_STYLES,
    INDOOR_TEST_SEEDS,
    INDOOR_TEST_STYLES,
    INDOOR_TRAIN_STYLES,
    INDOOR_VAL_STYLES,
    OUTDOOR_STYLES,
    STYLE_PARAMS,
    STYLES,
    TEST_STYLES,
    TRAIN_STYLES,
    VAL_STYLES,
    StyleParams,
)

__all__ = [
    "BLOCK",
    "BRICK",
    "BUILDING",
    "CONCRETE",
    "EXTERNAL_STYLES",
    "FACADE_PALETTES",
    "FLOOR",
    "FURNITURE",
    "GLASS",
    "GROUND",
    "HILL",
    "INDOOR_CEILING_M",
    "INDOOR_NAV_RES",
    "INDOOR_RENDER_RES",
    "INDOOR_SIZE_M",
    "INDOOR_FAMILIES",
    "INDOOR_STYLES",
    "INDOOR_TEST_SEEDS",
    "INDOOR_TEST_STYLES",
    "INDOOR_TRAIN_STYLES",
    "INDOOR_VAL_STYLES",
    "LIGHT",
    "MARKING",
    "OUTDOOR_NAV_RES",
    "OUTDOOR_RENDER_RES",
    "OUTDOOR_SIZE_M",
    "OUTDOOR_STYLES",
    "PARK",
    "PLASTER",
    "PLAZA",
    "ROAD",
    "SEMANTIC_NAMES",
    "SIDEWALK",
    "STYLES",
    "STYLE_PARAMS",
    "SUPER_BLOCK",
    "TEST_STYLES",
    "TRAIN_STYLES",
    "TREE",
    "VAL_STYLES",
    "WALL",
    "WATER",
    "City",
    "StyleParams",
    "city_from_geotiff",
    "city_from_height_map",
    "city_from_raster",
    "external_source",
    "file_sha256",
    "generate",
    "height_stats",
    "is_style",
    "register_external",
]

# --- external styles: the user's cities (LAS/LAZ, CityJSON, CityGML, GeoTIFF) ------------------------------
EXTERNAL_STYLES: dict[str, dict] = {}
"""Registered external styles: name -> ``{"kind": "las" | "cityjson" | "citygml" | "raster", "path":
absolute path, "sha256": hex, "options": {"res", "dtm", "footprints", "allow_no_crs"}}`` (the
:func:`common.cityio.load_city` options; ``dtm`` / ``footprints`` absolute paths or None).

:func:`generate` builds them with :func:`sim.realcity.read_city` and :func:`sim.realcity.city_from_raster`
(the seed only picks facade colours; ``size_m`` is ignored: the scene is the whole city). Register
with :func:`register_external`, or from a dataset's manifest with
:func:`pipeline.dataset.register_from_manifest`."""

_EXTERNAL_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_LOADED: dict[tuple, CityRaster] = {}
"""Imported cities of this process, by (path, sha256, options): importing a LAZ takes a while."""


def file_sha256(path: str) -> str:
    """Hex SHA-256 of a file's bytes; of a folder (CityGML tiles), of its files' relative paths and bytes
    in sorted order."""
    h = hashlib.sha256()
    if os.path.isdir(path):
        for root, dirs, files in os.walk(path):
            dirs.sort()
            for name in sorted(files):
                f = os.path.join(root, name)
                h.update(os.path.relpath(f, path).encode() + b"\0" + file_sha256(f).encode())
        return h.hexdigest()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _abs(path: str | None) -> str | None:
    return None if path is None else os.path.abspath(os.path.expanduser(str(path)))


def register_external(
    name: str,
    path: str,
    sha256: str | None = None,
    *,
    res: float | None = None,
    dtm: str | None = None,
    footprints: str | None = None,
    allow_no_crs: bool = False,
) -> dict:
    """Make ``generate(name, seed)`` build the city in ``path``: any file or folder
    :func:`common.cityio.load_city` reads (LAS/LAZ, CityJSON, CityGML, a height-above-ground or DSM
    GeoTIFF), imported with ``res``, ``dtm``, ``footprints`` and ``allow_no_crs`` as there.

    ``sha256`` (if given) must match the file's checksum, else :class:`ValueError` (the file changed
    since a dataset was written over it). A name of a procedural style is refused; registering a name
    again replaces the entry. Nothing is imported yet (that happens once per process, at the first
    :func:`generate` or :func:`external_source`). Returns the entry (see :data:`EXTERNAL_STYLES`).
    """
    if name in STYLES or not _EXTERNAL_NAME.match(name or ""):
        raise ValueError(f"bad external style name {name!r} (a procedural style name, or not [A-Za-z0-9_.-])")
    path = _abs(path) or ""
    if not os.path.exists(path):
        raise FileNotFoundError(f"external style {name!r}: no file {path}")
    kind = kind_of(path)
    for what, p in (("dtm", dtm), ("footprints", footprints)):
        if p is not None and not os.path.isfile(_abs(p) or ""):
            raise FileNotFoundError(f"external style {name!r}: no {what} file {p}")
    if res is not None and not res > 0:
        raise ValueError(f"external style {name!r}: res must be > 0, got {res}")
    digest = file_sha256(path)
    if sha256 and digest != sha256.lower():
        raise ValueError(f"external style {name!r}: {path} has sha256 {digest}, expected {sha256}")
    options = {
        "res": None if res is None else float(res),
        "dtm": _abs(dtm),
        "footprints": _abs(footprints),
        "allow_no_crs": bool(allow_no_crs),
    }
    entry = {"kind": kind, "path": path, "sha256": digest, "options": options}
    EXTERNAL_STYLES[name] = entry
    return {**entry, "options": dict(options)}


def external_source(name: str) -> CityRaster:
    """The imported city of the external style ``name`` (:func:`sim.realcity.read_city`; imported once
    per process and options)."""
    e = EXTERNAL_STYLES[name]
    o = e["options"]
    key = (e["path"], e["sha256"], tuple(sorted(o.items())))
    if key not in _LOADED:
        _LOADED[key] = read_city(e["path"], **o)
    return _LOADED[key]


def is_style(name: str) -> bool:
    """A procedural style (:data:`STYLES`) or a registered external one (:data:`EXTERNAL_STYLES`)."""
    return name in STYLES or name in EXTERNAL_STYLES


def generate(style: str, seed: int, size_m: float | None = None, render_res: float | None = None) -> City:
    """Generate a city of ``style`` (one of :data:`STYLES`), deterministic in ``(style, seed)``.

    ``size_m`` is the side of the square scene (default 1024 m outdoors, 32 m indoors) and
    ``render_res`` the fine cell size (default 0.5 m outdoors, 0.05 m indoors). The side is rounded
    to a whole number of navigation cells (2 m outdoors, 0.25 m indoors).
    A registered external style (:func:`register_external`) is its whole city, whatever ``size_m``, set
    in open ground up to :data:`sim.realcity.MIN_SIDE_M` a side when it is smaller.
    """
    if style in EXTERNAL_STYLES:
        return city_from_raster(
            external_source(style), render_res=render_res, seed=seed, style=style, min_side_m=MIN_SIDE_M
        )
    if style not in STYLES:
        raise ValueError(f"unknown style {style!r}; choose one of {STYLES} or register an external one")
    if style in INDOOR_STYLES:
        return generate_indoor(style, seed, size_m, render_res)
    return generate_outdoor(style, seed, size_m, render_res)
