"""CityGML (2.0, and 1.0 alike) buildings -> :class:`common.cityio.CityRaster`.

Read with lxml, by local name so that CityGML 1.0 and 2.0 (``bldg``, ``core``, ``gml`` namespaces)
both work. Each ``bldg:Building`` is one instance, its ``BuildingPart``\\ s and installations with it;
each building or part uses its highest LoD geometry: ``lod1Solid``, ``lod2Solid`` /
``lod2MultiSurface`` (its own or its boundary surfaces'), ``lod3MultiSurface``, ``lod4...``, LoD0
footprints and roof edges only when it has nothing else. Polygons come from ``gml:posList``,
``gml:pos`` or ``gml:coordinates`` rings, ``xlink:href`` references to polygons are followed. A
polygon's semantic type is its boundary surface's (``RoofSurface``, ``WallSurface``,
``GroundSurface``, ...): a building's ground is its lowest ``GroundSurface`` vertex, else its lowest
vertex (:func:`common.cityio.mesh.building_ground`).

The CRS is the ``srsName`` of the envelope or the geometries (one CRS a file). A geographic CRS has
its coordinates in the authority's axis order (EPSG:6697, PLATEAU: latitude, longitude, height) and is
reprojected to its UTM zone (:func:`common.cityio.mesh.to_metric`); a projected CRS is read easting
first, as CityGML writers do. Water bodies, vegetation, land use, transport areas and relief in the
same files are read as in :mod:`common.cityio.cityjson`.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np
from lxml import etree
from pyproj import CRS

from common.cityio import BUILDING, GROUND, VEGETATION, WATER, CityImportError, CityRaster
from common.cityio.mesh import Model3D, Surface, build_city, parse_crs, to_metric
from common.geotiff import crs_string

SUFFIXES = (".gml", ".xml")
"""Files of a folder that are read."""
LABEL_OF_ELEMENT = {
    "Building": BUILDING,
    "WaterBody": WATER,
    "PlantCover": VEGETATION,
    "SolitaryVegetationObject": VEGETATION,
    "LandUse": GROUND,
    "Road": GROUND,
    "Railway": GROUND,
    "Track": GROUND,
    "Square": GROUND,
    "ReliefFeature": GROUND,
    "TINRelief": GROUND,
}
"""Local name of a CityGML top-level feature -> label."""
OWNERS = ("Building", "BuildingPart", "BuildingInstallation")
"""Elements that choose their own LoD (a part may be modelled at another LoD than its building)."""
LOD_ELEMENT = re.compile(
    r"^lod([0-4])(Solid|MultiSolid|MultiSurface|CompositeSurface|Geometry|FootPrint|RoofEdge)$"
)
"""Geometry properties, with their LoD (curves, terrain intersections and implicit geometry are not)."""
POLYGONS = ("{*}Polygon", "{*}Triangle", "{*}Rectangle")
XLINK_HREF = "{http://www.w3.org/1999/xlink}href"
GML_ID = ("{http://www.opengis.net/gml}id", "{http://www.opengis.net/gml/3.2}id")


def _local(el: etree._Element) -> str:
    tag = el.tag
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _is_citygml(el: etree._Element) -> bool:
    return isinstance(el.tag, str) and "citygml" in el.tag


def _gml_id(el: etree._Element) -> str | None:
    for key in GML_ID:
        if key in el.attrib:
            return el.attrib[key]
    return None


def _dimension(el: etree._Element) -> int:
    """``srsDimension`` of ``el`` or its nearest ancestor that says, else 3."""
    while el is not None:
        d = el.get("srsDimension")
        if d:
            return int(d)
        el = el.getparent()
    return 3


def _ring(ring: etree._Element, where: str) -> np.ndarray:
    """float64 (N, 3) coordinates of a ``gml:LinearRing`` in the file's axis order (z 0 if 2D)."""
    pos_list = ring.find("{*}posList")
    try:
        if pos_list is not None:
            vals = np.array((pos_list.text or "").split(), dtype=np.float64)
            dim = _dimension(pos_list)
        else:
            pos = ring.findall("{*}pos")
            if pos:
                rows = [np.array((p.text or "").split(), dtype=np.float64) for p in pos]
                dim = len(rows[0])
                vals = np.concatenate(rows)
            else:
                coords = ring.find("{*}coordinates")
                text = (coords.text or "") if coords is not None else ""
                rows = [np.array(t.split(","), dtype=np.float64) for t in text.split()]
                dim = len(rows[0]) if rows else 3
                vals = np.concatenate(rows) if rows else np.zeros(0)
        pts = vals.reshape(-1, dim)
    except ValueError as e:
        raise CityImportError(f"{where}: malformed coordinates (line {ring.sourceline}): {e}") from e
    if dim == 2:
        pts = np.column_stack([pts, np.zeros(len(pts))])
    return pts[:, :3]


def _polygon_rings(poly: etree._Element, where: str) -> list[np.ndarray]:
    rings = []
    for part in ("{*}exterior", "{*}interior"):
        for boundary in poly.findall(part):
            ring = boundary.find("{*}LinearRing")
            if ring is not None:
                pts = _ring(ring, where)
                if len(pts) >= 3:
                    rings.append(pts)
    return rings


def _polygons_under(
    el: etree._Element, ids: dict[str, etree._Element], depth: int = 0
) -> list[etree._Element]:
    """The polygons inside ``el`` or referenced from it by ``xlink:href="#id"``."""
    found = [p for tag in POLYGONS for p in el.iter(tag)]
    if _local(el) in ("Polygon", "Triangle", "Rectangle") and el not in found:
        found.append(el)
    if depth < 4:
        for ref in el.iter():
            href = ref.get(XLINK_HREF)
            if href and href.startswith("#") and href[1:] in ids:
                found += _polygons_under(ids[href[1:]], ids, depth + 1)
    return found


def _semantic(poly: etree._Element) -> str:
    """The boundary surface a polygon belongs to (``RoofSurface``, ...), or empty."""
    el = poly.getparent()
    while el is not None:
        name = _local(el)
        if name in OWNERS or name in LABEL_OF_ELEMENT:
            return ""
        if _is_citygml(el) and name.endswith("Surface") and not name.startswith("lod"):
            return name
        el = el.getparent()
    return ""


def _owner(el: etree._Element) -> etree._Element | None:
    el = el.getparent()
    while el is not None and not (_local(el) in OWNERS and _is_citygml(el)):
        el = el.getparent()
    return el


def _feature_polygons(feature: etree._Element, ids: dict[str, etree._Element], lods: Counter[str]) -> list:
    """The polygons of a top-level feature: for each of its owners (itself, its building parts), those of
    the owner's highest LoD; a feature with no LoD property (relief's TIN) gives all its polygons."""
    by_owner: dict[etree._Element, dict[int, list]] = {}
    for el in feature.iter():
        m = LOD_ELEMENT.match(_local(el))
        if m is None:
            continue
        owner = _owner(el) if _local(feature) == "Building" else feature
        by_owner.setdefault(owner if owner is not None else feature, {}).setdefault(
            int(m.group(1)), []
        ).append(el)
    if not by_owner:
        return _polygons_under(feature, ids)
    out = []
    for levels in by_owner.values():
        for lod in sorted(levels, reverse=True):
            polys = [p for el in levels[lod] for p in _polygons_under(el, ids)]
            if polys:
                out += polys
                if _local(feature) == "Building":
                    lods[str(lod)] += 1
                break
    return out


def _read(path: Path) -> etree._ElementTree:
    parser = etree.XMLParser(huge_tree=True, resolve_entities=False, no_network=True)
    try:
        return etree.parse(str(path), parser)
    except OSError as e:
        raise CityImportError(f"{path}: cannot read: {e}") from e
    except etree.XMLSyntaxError as e:
        raise CityImportError(f"{path}: malformed XML: {e}") from e


def _file_crs(root: etree._Element, where: str) -> CRS | None:
    """The one CRS its ``srsName`` attributes name, None when there is none."""
    names = {el.get("srsName") for el in root.iter() if isinstance(el.tag, str) and el.get("srsName")}
    crss = [parse_crs(n, where) for n in sorted(names)]
    if any(not c.equals(crss[0]) for c in crss[1:]):
        raise CityImportError(f"{where}: more than one CRS in one file: {sorted(names)}")
    return crss[0] if crss else None


def _parse_file(path: Path, lods: Counter[str]) -> tuple[CRS | None, list[tuple[int, str, list]]]:
    """A file's CRS and its features: ``(label, key, [(semantic, rings)])``, rings in file coordinates."""
    where = str(path)
    root = _read(path).getroot()
    crs = _file_crs(root, where)
    ids = {i: el for el in root.iter() if isinstance(el.tag, str) and (i := _gml_id(el))}
    features = []
    for el in root.iter():
        name = _local(el)
        if name not in LABEL_OF_ELEMENT or not _is_citygml(el):
            continue
        up = el.getparent()
        while up is not None and not (_local(up) in LABEL_OF_ELEMENT and _is_citygml(up)):
            up = up.getparent()
        if up is not None:
            continue  # nested in another feature (a TIN in its relief, ...)
        polys = []
        seen = set()
        for poly in _feature_polygons(el, ids, lods):
            if poly in seen:
                continue
            seen.add(poly)
            rings = _polygon_rings(poly, where)
            if rings:
                polys.append((_semantic(poly), rings))
        key = _gml_id(el) or f"{path.name}:{el.sourceline}"
        features.append((LABEL_OF_ELEMENT[name], key, polys))
    return crs, features


def _files(path: Path) -> list[Path]:
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)
        if not files:
            raise CityImportError(f"{path}: no {'/'.join(SUFFIXES)} file in the folder")
        return files
    if not path.exists():
        raise CityImportError(f"{path}: no such file")
    return [path]


def load_citygml(path: str | Path, *, res: float = 1.0, allow_no_crs: bool = False) -> CityRaster:
    """The city in the CityGML file ``path``, or in every ``.gml`` / ``.xml`` file of the folder ``path``
    (one city), on a ``res``-metre grid (see the module docstring).

    Raises :class:`CityImportError` naming the file for a malformed file, a file with no CRS (unless
    ``allow_no_crs``: its coordinates are then taken as metres; then no file may have one), files whose
    CRSs cannot be brought together, or when there is no building at all.
    """
    path = Path(path)
    files = _files(path)
    lods: Counter[str] = Counter()
    out: CRS | None = None
    notes: list[str] = []
    models: list[Model3D] = []
    no_crs: list[str] = []
    for f in files:
        crs, features = _parse_file(f, lods)
        rings = [r for _, _, polys in features for _, rs in polys for r in rs]
        if crs is None:
            if not allow_no_crs:
                raise CityImportError(
                    f"{f}: no CRS (no srsName); pass allow_no_crs=True to take its coordinates as metres"
                )
            no_crs.append(f.name)
        elif rings:
            pts, out, more = to_metric(np.vstack(rings), crs, lat_first=True, out=out)
            notes += [n for n in more if n not in notes]
            if crs.is_compound and not any(n.startswith("compound CRS") for n in notes):
                notes.append(f"compound CRS {crs_string(crs)}: heights as in the file")
            split = np.cumsum([len(r) for r in rings])[:-1]
            it = iter(np.split(pts, split))
            features = [
                (lab, key, [(sem, [next(it) for _ in rs]) for sem, rs in polys])
                for lab, key, polys in features
            ]
        for label, key, polys in features:
            models.append(
                Model3D(label=label, key=key, surfaces=[Surface(rings=rs, semantic=s) for s, rs in polys])
            )
    if no_crs and out is not None:
        raise CityImportError(f"{path}: files without a CRS ({', '.join(no_crs)}) among files with one")
    if no_crs:
        notes.append("no srsName: coordinates taken as metres (allow_no_crs)")
    if lods:
        notes.append(
            "building geometry used, LoD: " + ", ".join(f"{k} x{n}" for k, n in sorted(lods.items()))
        )
    if len(files) > 1:
        notes.append(f"{len(files)} files read as one city")
    return build_city(
        models,
        res=res,
        crs=crs_string(out) if out is not None else "",
        sources=[str(f) for f in files],
        notes=notes,
    )
