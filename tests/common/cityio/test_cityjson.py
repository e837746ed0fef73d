"""CityJSON importer: synthetic boxes with known answers, bad files, and the Berg en Dal 3dfier file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.cityio import BUILDING, GROUND, VEGETATION, WATER, CityImportError
from common.cityio.cityjson import load_cityjson
from tests.conftest import ROOT

BERG_EN_DAL = ROOT.parent / "shared/data/real/berg_en_dal_3dfier_cityjson/3db_sub.json"
RD_NAP_URL = "https://www.opengis.net/def/crs/EPSG/0/7415"


def box(x0: float, y0: float, x1: float, y1: float, z0: float, z1: float) -> tuple[list, list]:
    """A box's 8 vertices and its Solid boundaries (one shell of 6 faces, outward)."""
    v = [
        [x0, y0, z0],
        [x1, y0, z0],
        [x1, y1, z0],
        [x0, y1, z0],
        [x0, y0, z1],
        [x1, y0, z1],
        [x1, y1, z1],
        [x0, y1, z1],
    ]
    faces = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return v, [[[f] for f in faces]]


def write(tmp_path: Path, doc: dict, name: str = "city.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def one_box_doc(*, crs: str | None = RD_NAP_URL, version: str = "2.0") -> dict:
    """A 10 m x 5 m x 10 m LoD1 box at x 100-110, y 200-205, base 5 m, its vertices integers in mm."""
    v, b = box(100, 200, 110, 205, 5, 15)
    scale, translate = [0.001, 0.001, 0.001], [100.0, 200.0, 5.0]
    ints = [[round((c - t) / s) for c, t, s in zip(p, translate, scale, strict=True)] for p in v]
    doc = {
        "type": "CityJSON",
        "version": version,
        "transform": {"scale": scale, "translate": translate},
        "CityObjects": {
            "b1": {"type": "Building", "geometry": [{"type": "Solid", "lod": "1", "boundaries": b}]}
        },
        "vertices": ints,
        "metadata": {},
    }
    if crs:
        doc["metadata"]["referenceSystem"] = crs
    return doc


def test_one_lod1_box_with_a_transform_is_10_m_inside_its_footprint_and_0_outside(tmp_path):
    city = load_cityjson(write(tmp_path, one_box_doc()))
    assert city.crs == "EPSG:28992"
    assert city.res == 1.0
    assert city.origin == (90.0, 190.0)  # 10 m margin
    inside = city.building_id == 1
    assert inside.sum() == 50  # centres strictly inside 10 m x 5 m
    rows, cols = np.nonzero(inside)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (10, 14, 10, 19)
    np.testing.assert_allclose(city.hag[inside], 10.0, atol=1e-6)
    assert (city.hag[~inside] == 0).all()
    assert (city.labels[inside] == BUILDING).all() and (city.labels[~inside] == GROUND).all()
    assert city.building_id.max() == 1


def test_cityjson_1_0_urn_crs_and_a_coarser_grid(tmp_path):
    city = load_cityjson(
        write(tmp_path, one_box_doc(crs="urn:ogc:def:crs:EPSG::7415", version="1.0")), res=2.5
    )
    assert city.crs == "EPSG:28992"
    assert city.res == 2.5
    assert city.building_id.sum() == 8  # centres at 101.25..108.75 (4) x 201.25, 203.75 (2)
    np.testing.assert_allclose(city.hag[city.building_id == 1], 10.0, atol=1e-6)


def test_no_crs_is_refused_unless_allowed(tmp_path):
    p = write(tmp_path, one_box_doc(crs=None))
    with pytest.raises(CityImportError, match=r"city\.json.*no CRS"):
        load_cityjson(p)
    city = load_cityjson(p, allow_no_crs=True)
    assert city.crs == ""
    assert city.building_id.sum() == 50


def test_malformed_and_empty_files_are_refused_naming_the_file(tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text('{"type": "CityJSON", "CityObjects": {')
    with pytest.raises(CityImportError, match=r"broken\.json.*malformed JSON"):
        load_cityjson(bad)
    other = write(tmp_path, {"type": "FeatureCollection"}, "geo.json")
    with pytest.raises(CityImportError, match=r"geo\.json.*not a CityJSON"):
        load_cityjson(other)
    doc = one_box_doc()
    doc["CityObjects"]["b1"]["type"] = "LandUse"
    with pytest.raises(CityImportError, match=r"nobldg\.json.*no buildings"):
        load_cityjson(write(tmp_path, doc, "nobldg.json"))
    doc = one_box_doc()
    doc["CityObjects"]["b1"]["geometry"][0]["boundaries"][0][0][0] = [0, 1, 99]
    with pytest.raises(CityImportError, match=r"badidx\.json.*malformed geometry"):
        load_cityjson(write(tmp_path, doc, "badidx.json"))


def gable(
    x0: float, y0: float, x1: float, y1: float, z0: float, eave: float, ridge: float
) -> tuple[list, list, list]:
    """A house with a ridge along x at the middle of y: vertices, Solid boundaries and semantic values
    (0 ground, 1 wall, 2 roof)."""
    ym = (y0 + y1) / 2
    v = [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0]]
    v += [[x0, y0, eave], [x1, y0, eave], [x1, y1, eave], [x0, y1, eave], [x0, ym, ridge], [x1, ym, ridge]]
    faces = [
        [0, 3, 2, 1],
        [0, 1, 5, 4],
        [1, 2, 6, 9, 5],
        [2, 3, 7, 6],
        [3, 0, 4, 8, 7],
        [4, 5, 9, 8],
        [9, 6, 7, 8],
    ]
    sem = [0, 1, 1, 1, 1, 2, 2]
    return v, [[[f] for f in faces]], sem


def test_lod2_gable_roof_heights_follow_the_roof_plane_and_parts_share_their_building(tmp_path):
    # part A: LoD1 box (top 5 m) and LoD2 gable (eave 4 m, ridge 8 m) over x 0-10, y 0-10, ground 2 m;
    # part B: an LoD1 box 3 m high next to it (x 10-14); both parts of building "house"
    va, ba, sem = gable(0, 0, 10, 10, 2, 6, 10)
    vb, bb = box(0, 0, 10, 10, 2, 7)
    vc, bc = box(10, 0, 14, 10, 2, 5)
    verts = va + vb + vc
    shift = lambda b, k: [[[[i + k for i in ring] for ring in face] for face in shell] for shell in b]  # noqa: E731
    doc = {
        "type": "CityJSON",
        "version": "1.1",
        "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/28992"},
        "CityObjects": {
            "house": {"type": "Building", "children": ["a", "b"]},
            "a": {
                "type": "BuildingPart",
                "parents": ["house"],
                "geometry": [
                    {"type": "Solid", "lod": "1", "boundaries": shift(bb, len(va))},
                    {
                        "type": "Solid",
                        "lod": "2.2",
                        "boundaries": ba,
                        "semantics": {
                            "surfaces": [
                                {"type": "GroundSurface"},
                                {"type": "WallSurface"},
                                {"type": "RoofSurface"},
                            ],
                            "values": [sem],
                        },
                    },
                ],
            },
            "b": {
                "type": "BuildingPart",
                "parents": ["house"],
                "geometry": [{"type": "Solid", "lod": "1", "boundaries": shift(bc, len(va) + len(vb))}],
            },
        },
        "vertices": verts,
    }
    city = load_cityjson(write(tmp_path, doc))
    assert city.building_id.max() == 1  # one building of two parts
    x = city.origin[0] + (np.arange(city.shape[1]) + 0.5) * city.res
    y = city.origin[1] + (np.arange(city.shape[0]) + 0.5) * city.res
    xx, yy = np.meshgrid(x, y)
    a = (xx > 0) & (xx < 10) & (yy > 0) & (yy < 10)
    # the LoD2 roof, not the LoD1 box: eave 4 m at y = 0 rising to 8 m at the ridge (y = 5)
    expected = 4.0 + 4.0 * (1 - np.abs(yy - 5.0) / 5.0)
    np.testing.assert_allclose(city.hag[a], expected[a], atol=1e-6)
    b = (xx > 10) & (xx < 14) & (yy > 0) & (yy < 10)
    np.testing.assert_allclose(city.hag[b], 3.0, atol=1e-6)
    assert (city.building_id[a | b] == 1).all() and (city.building_id[~(a | b)] == 0).all()


def test_water_vegetation_and_terrain_are_labelled_and_outside_them_is_no_data(tmp_path):
    vb, bb = box(0, 0, 10, 10, 0, 6)
    vt, bt = box(20, 0, 24, 4, 1, 9)  # a tree as a solid: 8 m over the terrain at 1 m
    ground = [[-10, -10, 1], [40, -10, 1], [40, 20, 1], [-10, 20, 1]]
    water = [[30, 10, 1], [38, 10, 1], [38, 18, 1], [30, 18, 1]]
    verts = vb + vt + ground + water
    n1, n2, n3 = len(vb), len(vb) + len(vt), len(vb) + len(vt) + 4
    doc = {
        "type": "CityJSON",
        "version": "2.0",
        "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/28992"},
        "CityObjects": {
            "b": {"type": "Building", "geometry": [{"type": "Solid", "lod": "1", "boundaries": bb}]},
            "t": {
                "type": "SolitaryVegetationObject",
                "geometry": [
                    {
                        "type": "Solid",
                        "lod": "1",
                        "boundaries": [[[[i + n1 for i in r] for r in f] for f in bt[0]]],
                    }
                ],
            },
            "g": {
                "type": "TINRelief",
                "geometry": [
                    {"type": "MultiSurface", "lod": "1", "boundaries": [[[n2, n2 + 1, n2 + 2, n2 + 3]]]}
                ],
            },
            "w": {
                "type": "WaterBody",
                "geometry": [
                    {"type": "MultiSurface", "lod": "1", "boundaries": [[[n3, n3 + 1, n3 + 2, n3 + 3]]]}
                ],
            },
            "s": {
                "type": "CityFurniture",
                "geometry": [{"type": "MultiSurface", "lod": "1", "boundaries": [[[n3, n3 + 1, n3 + 2]]]}],
            },
        },
        "vertices": verts,
    }
    city = load_cityjson(write(tmp_path, doc))
    assert (city.labels == VEGETATION).sum() == 16
    np.testing.assert_allclose(city.hag[city.labels == VEGETATION], 8.0, atol=1e-6)
    assert (city.labels == WATER).sum() == 64 and (city.hag[city.labels == WATER] == 0).all()
    np.testing.assert_allclose(
        city.hag[city.building_id == 1], 6.0, atol=1e-6
    )  # its own base, not the terrain
    assert (city.building_id == 1).sum() == 100
    assert np.isnan(city.hag).any()  # the margin beyond the terrain
    assert (city.hag[city.labels == GROUND][np.isfinite(city.hag[city.labels == GROUND])] == 0).all()
    assert any("CityFurniture x1" in n for n in city.notes)


def test_a_geographic_crs_is_reprojected_to_its_utm_zone(tmp_path):
    # a 10 m box near Groesbeek in WGS 84 lon/lat (CityJSON is always x, y, z: longitude first)
    lon, lat, dlon, dlat = 5.96, 51.78, 10 / 68900.0, 10 / 111250.0
    v, b = box(lon, lat, lon + dlon, lat + dlat, 40, 52)
    doc = {
        "type": "CityJSON",
        "version": "2.0",
        "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/4979"},
        "CityObjects": {
            "b": {"type": "Building", "geometry": [{"type": "Solid", "lod": "1", "boundaries": b}]}
        },
        "vertices": v,
    }
    city = load_cityjson(write(tmp_path, doc))
    assert city.crs == "EPSG:32631"
    assert any("UTM zone 31N" in n for n in city.notes)
    assert 90 <= (city.building_id == 1).sum() <= 110  # about 10 m x 10 m
    np.testing.assert_allclose(city.hag[city.building_id == 1], 12.0, atol=1e-6)


@pytest.fixture(scope="module")
def berg_en_dal():
    if not BERG_EN_DAL.exists():
        pytest.skip(f"shared data absent: {BERG_EN_DAL}")
    return load_cityjson(BERG_EN_DAL), json.loads(BERG_EN_DAL.read_text())


def test_berg_en_dal_buildings_have_their_own_vertex_heights(berg_en_dal):
    city, doc = berg_en_dal
    assert city.crs == "EPSG:28992"
    t = doc["transform"]
    v = np.asarray(doc["vertices"], dtype=np.float64) * t["scale"] + t["translate"]
    buildings = [o for o in doc["CityObjects"].values() if o["type"] == "Building"]
    assert len(buildings) == 26
    assert city.building_id.max() == 26
    for inst, o in enumerate(buildings, start=1):
        idx = [i for shell in o["geometry"][0]["boundaries"] for face in shell for ring in face for i in ring]
        z = v[idx, 2]
        cells = city.building_id == inst
        assert abs(float(city.hag[cells].max()) - (z.max() - z.min())) < 0.2
        assert abs(float(city.hag[cells].max()) - o["attributes"]["roofheight"]) < 0.2  # 3dfier's own figure
        area = float(o["attributes"]["shape_area"])  # BAG footprint, m2: 1 m cells count it
        assert abs(cells.sum() - area) <= 0.15 * area + 3


def test_berg_en_dal_terrain_water_and_forest(berg_en_dal):
    city, _ = berg_en_dal
    assert city.origin == (194882.0, 418800.0)
    assert city.shape == (5285, 1721)
    assert (city.labels == WATER).sum() > 1000 and (city.labels == VEGETATION).sum() > 10000
    # 3dfier lays the forest on the terrain: it has no height of its own
    assert float(np.nanmax(city.hag[city.labels == VEGETATION])) < 0.01
    assert np.isnan(city.hag).mean() > 0.9  # a scattered subset: mostly no data
