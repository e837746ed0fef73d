"""CityGML importer: synthetic boxes with known answers, bad files, and the Ingolstadt LoD3 and Tokyo
PLATEAU files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lxml import etree

from common.cityio import BUILDING, GROUND, CityImportError
from common.cityio.citygml import load_citygml
from tests.conftest import ROOT

DATA = ROOT.parent / "shared/data/real"
INGOLSTADT = DATA / "ingolstadt_lod3_citygml"
TOKYO = DATA / "tokyo_ota_plateau_citygml/53392642_bldg_6697_op2.gml"
BLDG = "{http://www.opengis.net/citygml/building/2.0}"

HEAD = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<core:CityModel xmlns:core="http://www.opengis.net/citygml/2.0" '
    'xmlns:bldg="http://www.opengis.net/citygml/building/2.0" xmlns:gml="http://www.opengis.net/gml" '
    'xmlns:xlink="http://www.w3.org/1999/xlink">\n'
)


def ring(pts: list[tuple[float, float, float]], *, as_pos: bool = False) -> str:
    pts = [*pts, pts[0]]
    if as_pos:
        body = "".join(f"<gml:pos>{x} {y} {z}</gml:pos>" for x, y, z in pts)
    else:
        body = "<gml:posList>" + " ".join(f"{x} {y} {z}" for x, y, z in pts) + "</gml:posList>"
    return f"<gml:Polygon><gml:exterior><gml:LinearRing>{body}</gml:LinearRing></gml:exterior></gml:Polygon>"


def box_faces(x0, y0, x1, y1, z0, z1) -> list[list[tuple[float, float, float]]]:
    return [
        [(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)],
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
        [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],
        [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],
        [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],
    ]


def lod1_building(gid: str, faces, *, as_pos: bool = False) -> str:
    members = "".join(f"<gml:surfaceMember>{ring(f, as_pos=as_pos)}</gml:surfaceMember>" for f in faces)
    return (
        f'<core:cityObjectMember><bldg:Building gml:id="{gid}"><bldg:lod1Solid><gml:Solid><gml:exterior>'
        f"<gml:CompositeSurface>{members}</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod1Solid>"
        "</bldg:Building></core:cityObjectMember>"
    )


def city(body: str, srs: str | None = "EPSG:25832") -> str:
    env = ""
    if srs:
        env = f'<gml:boundedBy><gml:Envelope srsName="{srs}" srsDimension="3"></gml:Envelope></gml:boundedBy>'
    return HEAD + env + body + "</core:CityModel>\n"


def write(tmp_path: Path, text: str, name: str = "city.gml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_one_lod1_box_is_10_m_inside_its_footprint_and_0_outside(tmp_path):
    # 10 m x 5 m, base 400 m (ellipsoidal-like heights, as in Ingolstadt), top 410 m
    p = write(tmp_path, city(lod1_building("b1", box_faces(678100, 5403600, 678110, 5403605, 400, 410))))
    c = load_citygml(p)
    assert c.crs == "EPSG:25832"
    assert c.origin == (678090.0, 5403590.0)
    inside = c.building_id == 1
    assert inside.sum() == 50
    rows, cols = np.nonzero(inside)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (10, 14, 10, 19)
    np.testing.assert_allclose(c.hag[inside], 10.0, atol=1e-6)
    assert (c.hag[~inside] == 0).all()
    assert (c.labels[inside] == BUILDING).all() and (c.labels[~inside] == GROUND).all()


def test_gml_pos_rings_and_a_lod2_gable_with_its_ground_surface(tmp_path):
    # LoD1 box (6 m) and LoD2 boundary surfaces: ground at 100 m, eave 104 m, ridge 108 m along x
    x0, y0, x1, y1, ym = 0.0, 0.0, 10.0, 10.0, 5.0
    roof = [
        [(x0, y0, 104), (x1, y0, 104), (x1, ym, 108), (x0, ym, 108)],
        [(x1, y1, 104), (x0, y1, 104), (x0, ym, 108), (x1, ym, 108)],
    ]
    ground = [[(x0, y0, 100), (x0, y1, 100), (x1, y1, 100), (x1, y0, 100)]]
    wall = [[(x0, y0, 99.5), (x1, y0, 99.5), (x1, y0, 104), (x0, y0, 104)]]  # lower than the ground surface

    def surface(kind, polys):
        ms = "".join(f"<gml:surfaceMember>{ring(p, as_pos=True)}</gml:surfaceMember>" for p in polys)
        return (
            f"<bldg:boundedBy><bldg:{kind}><bldg:lod2MultiSurface><gml:MultiSurface>{ms}</gml:MultiSurface>"
            f"</bldg:lod2MultiSurface></bldg:{kind}></bldg:boundedBy>"
        )

    lod1 = lod1_building("h", box_faces(x0, y0, x1, y1, 99, 105))
    lod2 = surface("RoofSurface", roof) + surface("GroundSurface", ground) + surface("WallSurface", wall)
    body = lod1.replace("</bldg:Building>", lod2 + "</bldg:Building>")
    c = load_citygml(write(tmp_path, city(body)))
    assert c.building_id.max() == 1
    assert any("LoD: 2 x1" in n for n in c.notes)
    xx, yy = np.meshgrid(
        c.origin[0] + (np.arange(c.shape[1]) + 0.5) * c.res,
        c.origin[1] + (np.arange(c.shape[0]) + 0.5) * c.res,
    )
    a = c.building_id == 1
    assert a.sum() == 100
    # ground = the GroundSurface (100 m), not the lowest wall vertex (99.5 m) nor the LoD1 box (99 m)
    np.testing.assert_allclose(c.hag[a], (4.0 + 4.0 * (1 - np.abs(yy - 5.0) / 5.0))[a], atol=1e-6)


def test_plateau_axis_order_latitude_first_is_reprojected_to_utm(tmp_path):
    # a 40 m (east-west) x 10 m (north-south) box in EPSG:6697, written latitude, longitude, height
    lat, lon = 35.54, 139.777
    dlat, dlon = 10 / 110950.0, 40 / 90690.0
    faces = [[(y, x, z) for x, y, z in f] for f in box_faces(lon, lat, lon + dlon, lat + dlat, 3.0, 15.0)]
    c = load_citygml(
        write(tmp_path, city(lod1_building("t", faces), srs="http://www.opengis.net/def/crs/EPSG/0/6697"))
    )
    assert c.crs == "EPSG:6691"  # JGD2011 / UTM zone 54N
    assert any("UTM zone 54N" in n for n in c.notes)
    rows, cols = np.nonzero(c.building_id == 1)
    assert (
        38 <= cols.max() - cols.min() + 1 <= 41 and 9 <= rows.max() - rows.min() + 1 <= 11
    )  # wide, not tall
    np.testing.assert_allclose(c.hag[c.building_id == 1], 12.0, atol=1e-6)


def test_a_folder_is_one_city_and_xlinks_are_followed(tmp_path):
    write(tmp_path, city(lod1_building("a", box_faces(0, 0, 10, 10, 0, 5))), "a.gml")
    # b's lod1Solid points at polygons kept elsewhere in the file by xlink:href
    faces = box_faces(20, 0, 30, 10, 1, 9)
    polys = "".join(
        ring(f).replace("<gml:Polygon>", f'<gml:Polygon gml:id="p{i}">') for i, f in enumerate(faces)
    )
    refs = "".join(f'<gml:surfaceMember xlink:href="#p{i}"/>' for i in range(len(faces)))
    body = (
        '<core:cityObjectMember><bldg:Building gml:id="b"><bldg:lod1Solid><gml:Solid><gml:exterior>'
        f"<gml:CompositeSurface>{refs}</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod1Solid>"
        f"<bldg:lod1MultiSurface><gml:MultiSurface>{polys}</gml:MultiSurface></bldg:lod1MultiSurface>"
        "</bldg:Building></core:cityObjectMember>"
    )
    write(tmp_path, city(body), "b.xml")
    (tmp_path / "readme.txt").write_text("not read")
    c = load_citygml(tmp_path)
    assert len(c.sources) == 2
    assert c.building_id.max() == 2
    np.testing.assert_allclose(c.hag[c.building_id == 1], 5.0, atol=1e-6)
    np.testing.assert_allclose(c.hag[c.building_id == 2], 8.0, atol=1e-6)
    assert (c.building_id == 2).sum() == 100


def test_no_crs_malformed_and_empty_files_are_refused_naming_the_file(tmp_path):
    body = lod1_building("b1", box_faces(0, 0, 10, 10, 0, 5))
    p = write(tmp_path, city(body, srs=None), "nocrs.gml")
    with pytest.raises(CityImportError, match=r"nocrs\.gml.*no CRS"):
        load_citygml(p)
    assert load_citygml(p, allow_no_crs=True).crs == ""
    with pytest.raises(CityImportError, match=r"broken\.gml.*malformed XML"):
        load_citygml(write(tmp_path, city(body)[:-40], "broken.gml"))
    with pytest.raises(CityImportError, match=r"empty\.gml.*no buildings"):
        load_citygml(write(tmp_path, city(""), "empty.gml"))
    with pytest.raises(CityImportError, match=r"badpos\.gml.*malformed coordinates"):
        load_citygml(write(tmp_path, city(body.replace("<gml:posList>0", "<gml:posList>x", 1)), "badpos.gml"))
    with pytest.raises(CityImportError, match=r"unknown CRS"):
        load_citygml(write(tmp_path, city(body, srs="EPSG:999999"), "badcrs.gml"))
    (tmp_path / "none").mkdir()
    with pytest.raises(CityImportError, match=r"none: no \.gml/\.xml file"):
        load_citygml(tmp_path / "none")


def z_values(el: etree._Element) -> np.ndarray:
    v = [float(x) for pl in el.iter("{*}posList") for x in pl.text.split()]
    return np.array(v[2::3])


def test_ingolstadt_lod3_block_heights_against_each_file(tmp_path):
    if not INGOLSTADT.exists():
        pytest.skip(f"shared data absent: {INGOLSTADT}")
    c = load_citygml(INGOLSTADT)
    assert c.crs == "EPSG:32632"
    assert len(c.sources) == 15
    # 15 files, 16 bldg:Building (4018209.xml holds two): one instance each
    assert c.building_id.max() == 16
    assert any("LoD: 3" in n for n in c.notes)
    inst = 0
    for f in sorted(INGOLSTADT.glob("*.xml")):
        for b in etree.parse(str(f)).getroot().iter(f"{BLDG}Building"):
            inst += 1
            z = z_values(b)
            ground = min(z_values(g).min() for g in b.iter(f"{BLDG}GroundSurface"))
            top = float(c.hag[c.building_id == inst].max())
            # the top sampled at 1 m cell centres: at most the file's top above its ground, ridges a bit under
            assert z.max() - ground - 0.4 <= top <= z.max() - ground + 0.1, (f.name, top, z.max() - ground)
            assert 7.0 <= top <= 18.0
            assert 50 <= (c.building_id == inst).sum() <= 260  # footprints of 54-255 m2
    assert inst == 16


def test_tokyo_plateau_heights_match_measured_height(tmp_path):
    if not TOKYO.exists():
        pytest.skip(f"shared data absent: {TOKYO}")
    c = load_citygml(TOKYO)
    assert c.crs == "EPSG:6691"  # JGD2011 / UTM zone 54N
    assert any("EPSG:6697" in n and "UTM zone 54N" in n for n in c.notes)
    assert c.building_id.max() == 8
    assert any("LoD: 2 x8" in n for n in c.notes)
    buildings = list(etree.parse(str(TOKYO)).getroot().iter(f"{BLDG}Building"))
    assert len(buildings) == 8
    for inst, b in enumerate(buildings, start=1):
        measured = float(b.find(f"{BLDG}measuredHeight").text)
        lod2 = np.concatenate([z_values(e) for e in b.iter(f"{BLDG}lod2MultiSurface")])
        top = float(c.hag[c.building_id == inst].max())
        # the LoD2 model's own height (ground surface to top), sampled at cell centres
        assert abs(top - (lod2.max() - lod2.min())) < 0.05
        # PLATEAU's measuredHeight (from LiDAR) differs from the LoD2 model's by up to 0.73 m here
        assert abs(top - measured) < 1.0, (inst, top, measured)
