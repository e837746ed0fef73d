"""3D city models (CityJSON, CityGML) -> :class:`common.cityio.CityRaster`: the part both importers
share once their file is parsed.

A parser turns its file into :class:`Model3D` objects (polygons in metres of one projected CRS, with
their class and the building they belong to); :func:`build_city` rasterises them onto a north-up grid:

* each polygon that is not a wall is projected onto the grid; a cell whose centre lies inside it gets
  the polygon's plane height at that centre (so sloped roofs are exact, not flattened to one value);
  a cell takes the highest polygon over it (:func:`rasterise_surfaces`);
* a building's ground is the lowest vertex of its ``GroundSurface`` polygons, else its lowest vertex;
  the height above ground of a cell is the building's top there minus that ground; one instance per
  building (its parts, installations and so on share it);
* terrain (relief, land use, roads) is ground at 0 m, water is :data:`WATER` at 0 m, vegetation is
  its top minus the terrain under it (else minus its own lowest surface in that cell);
* outside every object: 0 m ground when the model has no terrain or water objects (a buildings-only
  model), else NaN (no data: the model says nothing there).

:func:`metric_crs` and :func:`to_metric` bring the source's coordinates into a projected metric CRS
(a compound CRS's horizontal part; a geographic or non-metre CRS -> its UTM zone, chosen with pyproj).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import matplotlib.path as mpath
import numpy as np
from pyproj import CRS, Transformer
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from pyproj.exceptions import CRSError

from common.cityio import BUILDING, GROUND, VEGETATION, WATER, CityImportError, CityRaster
from common.geotiff import crs_string

MARGIN_M = 10.0
"""Metres of grid kept around the objects' bounding box, so a building is never cut by the border."""
WALL_NZ = 0.01
"""A polygon whose unit normal has ``|n_z|`` below this (steeper than about 89.4 degrees) is a wall: it
covers no area on the grid."""
GROUND_SURFACES = ("GroundSurface",)
"""Semantic surface types whose lowest vertex is the building's ground."""


@dataclass
class Surface:
    """One planar polygon of a model."""

    rings: list[np.ndarray]
    """float64 (N, 3) metres: the exterior ring, then its holes (closing vertex optional)."""
    semantic: str = ""
    """Its semantic type (``RoofSurface``, ``WallSurface``, ``GroundSurface``, ...), or empty."""


@dataclass
class Model3D:
    """One city object, ready to rasterise."""

    label: int
    """:data:`BUILDING`, :data:`VEGETATION`, :data:`WATER` or :data:`GROUND` (terrain)."""
    key: str
    """For a building, the id of the building it belongs to (a part's parent): one instance per key."""
    surfaces: list[Surface] = field(default_factory=list)


@dataclass(frozen=True)
class Grid:
    """A north-up grid: cell ``(r, c)`` is centred at ``(x0 + (c + 0.5) res, y0 + (r + 0.5) res)``."""

    x0: float
    y0: float
    res: float
    height: int
    width: int


def grid_around(xy_min: np.ndarray, xy_max: np.ndarray, res: float, margin: float = MARGIN_M) -> Grid:
    """The grid covering ``[xy_min, xy_max]`` plus ``margin`` metres, its origin on a multiple of ``res``."""
    x0 = math.floor((xy_min[0] - margin) / res) * res
    y0 = math.floor((xy_min[1] - margin) / res) * res
    width = max(1, math.ceil((xy_max[0] + margin - x0) / res))
    height = max(1, math.ceil((xy_max[1] + margin - y0) / res))
    return Grid(float(x0), float(y0), float(res), int(height), int(width))


def _normals(exteriors: list[np.ndarray]) -> np.ndarray:
    """The (unnormalised) normals of 3D rings, float64 (K, 3), by Newell's method."""
    pts = np.vstack(exteriors)
    sizes = np.array([len(e) for e in exteriors])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    nxt_idx = np.arange(len(pts)) + 1
    nxt_idx[starts + sizes - 1] = starts  # each ring's last vertex pairs with its first
    a, b = pts, pts[nxt_idx]
    terms = np.column_stack(
        [
            (a[:, 1] - b[:, 1]) * (a[:, 2] + b[:, 2]),
            (a[:, 2] - b[:, 2]) * (a[:, 0] + b[:, 0]),
            (a[:, 0] - b[:, 0]) * (a[:, 1] + b[:, 1]),
        ]
    )
    return np.add.reduceat(terms, starts, axis=0)


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _path_2d(rings: list[np.ndarray]) -> mpath.Path:
    """The 2D projection of a polygon as a matplotlib path whose nonzero-winding interior is the polygon:
    the exterior counter-clockwise, the holes clockwise."""
    if len(rings) == 1:
        return mpath.Path(rings[0][:, :2])
    parts = []
    for i, ring in enumerate(rings):
        xy = ring[:, :2]
        if (i == 0) != (_signed_area(xy) > 0):
            xy = xy[::-1]
        parts.append(mpath.Path(np.vstack([xy, xy[:1]]), closed=True))
    return mpath.Path.make_compound_path(*parts)


def rasterise_surfaces(
    surfaces: list[Surface], grid: Grid
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]] | None:
    """The highest and lowest polygon height over each cell of the window that ``surfaces`` cover.

    Returns ``(top, bottom, (r0, c0))``: float64 (h, w) metres, NaN where no polygon covers the cell's
    centre, for the window whose first cell is ``(r0, c0)`` of ``grid``; None when no polygon covers a
    cell centre (every polygon a wall, or smaller than a cell).
    """
    flat = [s for s in surfaces if len(s.rings) and len(s.rings[0]) >= 3]
    if not flat:
        return None
    ext = [s.rings[0] for s in flat]
    normals = _normals(ext)
    norm = np.linalg.norm(normals, axis=1)
    lo = np.array([e.min(axis=0) for e in ext])
    hi = np.array([e.max(axis=0) for e in ext])
    # cell centres inside each polygon's 2D bounding box: columns c_a..c_b, rows r_a..r_b
    c_a = np.maximum(0, np.ceil((lo[:, 0] - grid.x0) / grid.res - 0.5)).astype(np.int64)
    c_b = np.minimum(grid.width - 1, np.floor((hi[:, 0] - grid.x0) / grid.res - 0.5)).astype(np.int64)
    r_a = np.maximum(0, np.ceil((lo[:, 1] - grid.y0) / grid.res - 0.5)).astype(np.int64)
    r_b = np.minimum(grid.height - 1, np.floor((hi[:, 1] - grid.y0) / grid.res - 0.5)).astype(np.int64)
    keep = (norm > 0) & (np.abs(normals[:, 2]) >= WALL_NZ * norm) & (c_b >= c_a) & (r_b >= r_a)
    if not keep.any():
        return None
    r_lo, r_hi = int(r_a[keep].min()), int(r_b[keep].max()) + 1
    c_lo, c_hi = int(c_a[keep].min()), int(c_b[keep].max()) + 1
    top = np.full((r_hi - r_lo, c_hi - c_lo), np.nan)
    bottom = np.full_like(top, np.nan)
    for i in np.flatnonzero(keep):
        cs = np.arange(c_a[i], c_b[i] + 1)
        rs = np.arange(r_a[i], r_b[i] + 1)
        cc = np.tile(cs, len(rs))
        rr = np.repeat(rs, len(cs))
        x = grid.x0 + (cc + 0.5) * grid.res
        y = grid.y0 + (rr + 0.5) * grid.res
        inside = _path_2d(flat[i].rings).contains_points(np.column_stack([x, y]))
        if not inside.any():
            continue
        x, y = x[inside], y[inside]
        n, p0 = normals[i], ext[i].mean(axis=0)
        z = p0[2] - (n[0] * (x - p0[0]) + n[1] * (y - p0[1])) / n[2]
        z = np.clip(z, lo[i, 2], hi[i, 2])
        ri, ci = rr[inside] - r_lo, cc[inside] - c_lo
        top[ri, ci] = np.fmax(top[ri, ci], z)
        bottom[ri, ci] = np.fmin(bottom[ri, ci], z)
    if np.isnan(top).all():
        return None
    return top, bottom, (r_lo, c_lo)


def building_ground(surfaces: list[Surface]) -> float:
    """A building's ground, metres: the lowest vertex of its ground surfaces, else its lowest vertex."""
    ground = [s.rings[0][:, 2].min() for s in surfaces if s.semantic in GROUND_SURFACES and len(s.rings)]
    if ground:
        return float(min(ground))
    return float(min(r[:, 2].min() for s in surfaces for r in s.rings if len(r)))


def _cell_of_centre(surfaces: list[Surface], grid: Grid) -> tuple[int, int]:
    """The grid cell holding the mean of a small object's vertices."""
    pts = np.vstack([r for s in surfaces for r in s.rings])
    c = int(np.clip((pts[:, 0].mean() - grid.x0) // grid.res, 0, grid.width - 1))
    r = int(np.clip((pts[:, 1].mean() - grid.y0) // grid.res, 0, grid.height - 1))
    return r, c


def build_city(
    objects: list[Model3D],
    *,
    res: float,
    crs: str,
    sources: list[str],
    notes: list[str],
    margin: float = MARGIN_M,
) -> CityRaster:
    """Rasterise parsed city objects (see the module docstring for the rules).

    Args:
        objects: the model's objects, coordinates in metres of ``crs``.
        res: cell side, metres.
        crs: the objects' projected CRS (``EPSG:<code>``, WKT, or empty).
        sources: the files they came from (named in errors).
        notes: what the parser decided; this adds its own.
    """
    if not (np.isfinite(res) and res > 0):
        raise CityImportError(f"{sources}: res must be > 0 metres, got {res}")
    objects = [o for o in objects if any(len(s.rings) and len(s.rings[0]) >= 3 for s in o.surfaces)]
    buildings = [o for o in objects if o.label == BUILDING]
    if not buildings:
        raise CityImportError(f"{', '.join(sources)}: no buildings with a polygon")
    pts = np.vstack([r for o in objects for s in o.surfaces for r in s.rings if len(r)])
    grid = grid_around(pts[:, :2].min(axis=0), pts[:, :2].max(axis=0), res, margin)
    shape = (grid.height, grid.width)
    has_terrain = any(o.label in (GROUND, WATER) for o in objects)
    hag = np.full(shape, np.nan if has_terrain else 0.0, dtype=np.float32)
    labels = np.full(shape, GROUND, dtype=np.uint8)
    building_id = np.zeros(shape, dtype=np.int32)
    terrain = np.full(shape, np.nan, dtype=np.float32)
    notes = list(notes)
    notes.append(
        "cells outside every object: no data (NaN), the model has terrain"
        if has_terrain
        else "cells outside every object: ground at 0 m (the model has no terrain objects)"
    )

    for o in objects:
        if o.label not in (GROUND, WATER):
            continue
        got = rasterise_surfaces(o.surfaces, grid)
        if got is None:
            continue
        top, _, (r0, c0) = got
        win = (slice(r0, r0 + top.shape[0]), slice(c0, c0 + top.shape[1]))
        cover = np.isfinite(top)
        terrain[win] = np.where(cover, np.fmax(terrain[win], top), terrain[win])
        hag[win][cover] = 0.0
        if o.label == WATER:
            labels[win][cover] = WATER

    for o in objects:
        if o.label != VEGETATION:
            continue
        got = rasterise_surfaces(o.surfaces, grid)
        if got is None:
            continue
        top, bottom, (r0, c0) = got
        win = (slice(r0, r0 + top.shape[0]), slice(c0, c0 + top.shape[1]))
        cover = np.isfinite(top)
        under = np.where(np.isfinite(terrain[win]), terrain[win], bottom)
        h = np.maximum(top - under, 0.0)
        cur = hag[win]
        take = cover & ((labels[win] != VEGETATION) | ~(cur >= h))
        cur[take] = h[take]
        labels[win][take] = VEGETATION

    keys: dict[str, list[Surface]] = {}
    for o in buildings:
        keys.setdefault(o.key, []).extend(o.surfaces)
    best = np.full(shape, -np.inf, dtype=np.float32)
    small = 0
    for inst, surfaces in enumerate(keys.values(), start=1):
        ground = building_ground(surfaces)
        got = rasterise_surfaces(surfaces, grid)
        if got is None:
            small += 1
            r, c = _cell_of_centre(surfaces, grid)
            top = np.array([[max(rg[:, 2].max() for s in surfaces for rg in s.rings)]])
            r0, c0 = r, c
        else:
            top, _, (r0, c0) = got
        win = (slice(r0, r0 + top.shape[0]), slice(c0, c0 + top.shape[1]))
        h = (top - ground).astype(np.float32)
        take = np.isfinite(h) & (h > best[win])
        best[win][take] = h[take]
        building_id[win][take] = inst
    inside = building_id > 0
    hag[inside] = np.maximum(best[inside], 0.0)
    labels[inside] = BUILDING
    if small:
        notes.append(f"{small} building(s) smaller than a cell: each kept as the one cell at its centre")
    return CityRaster(
        hag=hag,
        labels=labels,
        building_id=building_id,
        origin=(grid.x0, grid.y0),
        res=grid.res,
        crs=crs,
        sources=list(sources),
        notes=notes,
    )


def parse_crs(text: str, where: str) -> CRS:
    """The CRS named by ``text`` (``EPSG:n``, an OGC URN or URL, WKT), or :class:`CityImportError`."""
    try:
        return CRS.from_user_input(text.strip())
    except CRSError as e:
        raise CityImportError(f"{where}: unknown CRS {text!r}: {e}") from e


def metric_crs(crs: CRS, lon_lat: np.ndarray) -> tuple[CRS, list[str]]:
    """The projected metric CRS to grid a model in ``crs`` (whose points, as longitude/latitude in
    degrees, float64 (N, 2), are ``lon_lat``): its horizontal part when that is projected in metres,
    else the UTM zone of the points' centre on the same datum where pyproj knows one (WGS 84 else)."""
    horiz = crs.sub_crs_list[0] if crs.is_compound else crs
    if horiz.is_projected and all(a.unit_conversion_factor == 1.0 for a in horiz.axis_info[:2]):
        return horiz, []
    lo, hi = lon_lat.min(axis=0), lon_lat.max(axis=0)
    lon, lat = (float(v) for v in (lo + hi) / 2)
    centre = AreaOfInterest(lon, lat, lon, lat)
    datum = horiz.geodetic_crs.name if horiz.geodetic_crs is not None else "WGS 84"
    found = query_utm_crs_info(datum_name=datum, area_of_interest=centre) or query_utm_crs_info(
        datum_name="WGS 84", area_of_interest=centre
    )
    if not found:
        raise CityImportError(f"no UTM zone at longitude {lon:.4f}, latitude {lat:.4f}")
    zone = found[0]
    note = (
        f"{crs_string(crs)} ({crs.name}) is not metric: reprojected with pyproj to "
        f"{zone.auth_name}:{zone.code} ({zone.name}), the UTM zone of the model's centre; heights kept"
    )
    return CRS.from_authority(zone.auth_name, zone.code), [note]


def to_metric(
    xyz: np.ndarray, crs: CRS, *, lat_first: bool, out: CRS | None = None
) -> tuple[np.ndarray, CRS, list[str]]:
    """``xyz`` (float64 (N, 3), in ``crs``; ``lat_first`` when a geographic CRS's coordinates come
    latitude first) in a projected metric CRS: ``out`` when given, else :func:`metric_crs`'s choice.
    Returns the points (x east, y north, z metres), that CRS and notes."""
    xyz = np.asarray(xyz, dtype=np.float64)
    horiz = crs.sub_crs_list[0] if crs.is_compound else crs
    x, y = (xyz[:, 1], xyz[:, 0]) if lat_first and horiz.is_geographic else (xyz[:, 0], xyz[:, 1])
    notes: list[str] = []
    if out is None:
        metric = horiz.is_projected and all(a.unit_conversion_factor == 1.0 for a in horiz.axis_info[:2])
        if horiz.is_geographic or metric:
            lon_lat = np.column_stack([x, y])  # degrees; not used for a metric projected CRS
        else:
            lon, lat = Transformer.from_crs(horiz, horiz.geodetic_crs, always_xy=True).transform(x, y)
            lon_lat = np.column_stack([lon, lat])
        out, notes = metric_crs(crs, lon_lat)
    z = xyz[:, 2]
    if crs.is_compound and len(crs.sub_crs_list) > 1:
        factor = crs.sub_crs_list[1].axis_info[0].unit_conversion_factor
    elif horiz.is_projected:  # no vertical CRS: heights in the horizontal unit (as las.py takes them)
        factor = horiz.axis_info[0].unit_conversion_factor
    else:
        factor = 1.0
    if factor != 1.0:
        z = z * factor
        notes.append(f"heights converted to metres (x {factor})")
    if not horiz.equals(out):
        x, y = Transformer.from_crs(horiz, out, always_xy=True).transform(x, y)
    return np.column_stack([x, y, z]), out, notes
