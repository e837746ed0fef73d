"""CityJSON (1.0, 1.1, 2.0) -> :class:`common.cityio.CityRaster`.

Read with plain :mod:`json`: ``vertices`` (integers with a ``transform``, or reals), the CRS from
``metadata.referenceSystem`` (an OGC URN ``urn:ogc:def:crs:EPSG::7415`` or URL
``https://www.opengis.net/def/crs/EPSG/0/7415``; a compound CRS gives its horizontal part). Each city
object uses its highest LoD geometry (``MultiSurface``, ``CompositeSurface``, ``Solid``, ``MultiSolid``,
``CompositeSolid``, or a ``GeometryInstance`` of a template), with its semantic surfaces where it has
them. Buildings, their parts and installations make one instance per root building; ``WaterBody`` is
water, ``PlantCover`` and ``SolitaryVegetationObject`` vegetation, ``TINRelief``, ``LandUse``, ``Road``,
``Railway``, ``TransportSquare`` and ``Waterway`` terrain; other types are left out (and named in
``notes``). The rasterisation rules are :mod:`common.cityio.mesh`'s.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from common.cityio import BUILDING, GROUND, VEGETATION, WATER, CityImportError, CityRaster
from common.cityio.mesh import Model3D, Surface, build_city, parse_crs, to_metric
from common.geotiff import crs_string

LABEL_OF_TYPE = {
    "WaterBody": WATER,
    "PlantCover": VEGETATION,
    "SolitaryVegetationObject": VEGETATION,
    "TINRelief": GROUND,
    "LandUse": GROUND,
    "Road": GROUND,
    "Railway": GROUND,
    "TransportSquare": GROUND,
    "Waterway": GROUND,
}
"""CityJSON object type -> label, for the types that are not buildings."""
SURFACE_TYPES = ("MultiSurface", "CompositeSurface")
SOLID_TYPES = ("Solid",)
MULTI_SOLID_TYPES = ("MultiSolid", "CompositeSolid")


def _is_building(kind: str) -> bool:
    """``Building``, ``BuildingPart``, ``BuildingInstallation``, ``BuildingStorey``, ... (1.x and 2.0)."""
    return kind.startswith("Building")


def _lod(geometry: dict[str, Any], templates: list[dict[str, Any]]) -> float:
    lod = geometry.get("lod")
    if geometry.get("type") == "GeometryInstance":
        t = geometry.get("template")
        lod = templates[t].get("lod") if isinstance(t, int) and 0 <= t < len(templates) else None
    try:
        return float(lod)  # 1.0 has numbers or strings ("1"), 1.1+ strings ("1.2")
    except (TypeError, ValueError):
        return -1.0


def _surfaces_of(boundaries: list, kind: str) -> list[list[list[int]]]:
    """The polygons (rings of vertex indices) of a geometry's ``boundaries``, in the order its semantic
    ``values`` flatten to."""
    if kind in SURFACE_TYPES:
        return list(boundaries)
    if kind in SOLID_TYPES:
        return [s for shell in boundaries for s in shell]
    if kind in MULTI_SOLID_TYPES:
        return [s for solid in boundaries for shell in solid for s in shell]
    return []


def _semantic_values(semantics: dict[str, Any] | None, kind: str, n: int) -> list[str]:
    """The semantic type of each of the ``n`` polygons, flattened like :func:`_surfaces_of`."""
    if not semantics:
        return [""] * n
    values = semantics.get("values")
    surfaces = semantics.get("surfaces") or []
    if values is None:
        return [""] * n
    if kind in SOLID_TYPES:
        values = [v for shell in values for v in (shell or [])]
    elif kind in MULTI_SOLID_TYPES:
        values = [v for solid in values for shell in (solid or []) for v in (shell or [])]
    out = []
    for v in values:
        ok = isinstance(v, int) and 0 <= v < len(surfaces)
        out.append(str(surfaces[v].get("type", "")) if ok else "")
    return (out + [""] * n)[:n]


def _geometry_surfaces(
    geometry: dict[str, Any], vertices: np.ndarray, templates: dict[str, Any]
) -> list[Surface]:
    """The polygons of one geometry object, vertices float64 (N, 3) in the file's CRS."""
    kind = geometry.get("type", "")
    if kind == "GeometryInstance":
        tpls = templates.get("templates") or []
        tverts = np.asarray(templates.get("vertices-templates") or [], dtype=np.float64).reshape(-1, 3)
        t = tpls[geometry["template"]]
        matrix = np.asarray(geometry.get("transformationMatrix", np.eye(4).ravel()), dtype=np.float64)
        ref = vertices[geometry["boundaries"][0]]
        homo = np.column_stack([tverts, np.ones(len(tverts))]) @ matrix.reshape(4, 4).T
        placed = homo[:, :3] + ref
        return _geometry_surfaces(t, placed, {})
    polys = _surfaces_of(geometry.get("boundaries") or [], kind)
    sems = _semantic_values(geometry.get("semantics"), kind, len(polys))
    out = []
    for poly, sem in zip(polys, sems, strict=True):
        rings = [vertices[np.asarray(r, dtype=np.int64)] for r in poly if len(r) >= 3]
        if rings:
            out.append(Surface(rings=rings, semantic=sem))
    return out


def _root(oid: str, objects: dict[str, Any]) -> str:
    """The top of ``oid``'s ``parents`` chain (a building part's building)."""
    seen = {oid}
    while True:
        parents = objects.get(oid, {}).get("parents") or []
        if not parents or parents[0] in seen or parents[0] not in objects:
            return oid
        oid = parents[0]
        seen.add(oid)


def _read(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            doc = json.load(f)
    except OSError as e:
        raise CityImportError(f"{path}: cannot read: {e}") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CityImportError(f"{path}: malformed JSON: {e}") from e
    if not isinstance(doc, dict) or doc.get("type") != "CityJSON":
        raise CityImportError(f'{path}: not a CityJSON file (no "type": "CityJSON" at the top)')
    return doc


def _vertices(doc: dict[str, Any], path: Path) -> np.ndarray:
    """float64 (N, 3): the file's vertices, ``transform`` applied."""
    try:
        v = np.asarray(doc.get("vertices") or [], dtype=np.float64).reshape(-1, 3)
        t = doc.get("transform")
        if t is not None:
            v = v * np.asarray(t["scale"], dtype=np.float64) + np.asarray(t["translate"], dtype=np.float64)
    except (ValueError, TypeError, KeyError) as e:
        raise CityImportError(f"{path}: malformed vertices or transform: {e}") from e
    return v


def load_cityjson(path: str | Path, *, res: float = 1.0, allow_no_crs: bool = False) -> CityRaster:
    """The city in the CityJSON file ``path`` on a ``res``-metre grid (see the module docstring).

    Raises :class:`CityImportError` for a file that is not CityJSON or is malformed, one with no CRS
    (unless ``allow_no_crs``: its coordinates are then taken as metres), or one with no building.
    """
    path = Path(path)
    doc = _read(path)
    vertices = _vertices(doc, path)
    objects = doc.get("CityObjects")
    if not isinstance(objects, dict) or not objects:
        raise CityImportError(f"{path}: no CityObjects")
    ref = (doc.get("metadata") or {}).get("referenceSystem")
    notes: list[str] = [f"CityJSON {doc.get('version', '?')}"]
    if ref:
        src = parse_crs(str(ref), str(path))
        if len(vertices):
            vertices, out, more = to_metric(vertices, src, lat_first=False)
        else:
            out, more = src, []
        crs = crs_string(out)
        notes += more
        if src.is_compound:
            notes.append(f"compound CRS {crs_string(src)}: its horizontal part {crs}, heights as in the file")
    elif allow_no_crs:
        crs = ""
        notes.append("no metadata.referenceSystem: coordinates taken as metres (allow_no_crs)")
    else:
        raise CityImportError(
            f"{path}: no CRS (metadata.referenceSystem); "
            "pass allow_no_crs=True to take its coordinates as metres"
        )

    templates = doc.get("geometry-templates") or {}
    tpl_list = templates.get("templates") or []
    models: list[Model3D] = []
    skipped: Counter[str] = Counter()
    lods: Counter[str] = Counter()
    for oid, obj in objects.items():
        kind = str(obj.get("type", ""))
        label = BUILDING if _is_building(kind) else LABEL_OF_TYPE.get(kind)
        geoms = list(obj.get("geometry") or [])
        if label is None:
            if geoms:
                skipped[kind] += 1
            continue
        if not geoms:
            continue
        top = max(_lod(g, tpl_list) for g in geoms)
        try:
            surfaces = [
                s
                for g in geoms
                if _lod(g, tpl_list) == top
                for s in _geometry_surfaces(g, vertices, templates)
            ]
        except (IndexError, KeyError, TypeError, ValueError) as e:
            raise CityImportError(f"{path}: malformed geometry of {kind} {oid!r}: {e}") from e
        if label == BUILDING:
            lods[f"{top:g}"] += 1
        models.append(Model3D(label=label, key=_root(oid, objects), surfaces=surfaces))
    if lods:
        notes.append(
            "building geometry used, LoD: " + ", ".join(f"{k} x{n}" for k, n in sorted(lods.items()))
        )
    if skipped:
        notes.append("left out: " + ", ".join(f"{k} x{n}" for k, n in sorted(skipped.items())))
    return build_city(models, res=res, crs=crs, sources=[str(path)], notes=notes)
