"""LAS/LAZ point clouds -> CityRaster (common.cityio.las)."""

import os

import laspy
import numpy as np
import pytest
from pyproj import CRS

from common.cityio import BUILDING, CityImportError
from common.cityio.las import load_las

REAL = os.path.normpath(
    os.path.join(os.path.dirname(__file__), "..", "..", "..", "..", "shared", "data", "real")
)
MONT = os.path.join(REAL, "montpellier_lidarhd")
AUTZEN = os.path.join(REAL, "autzen_lidar", "autzen_trim.laz")


def _write(path, crs=True, box_h=6.0, classes=True):
    """A 40 m x 40 m ground plane at z = 100 (class 2, 4 points/m2) and a 10 m x 10 m box of class 6
    at 100 + ``box_h`` (x 10..20, y 20..30), in EPSG:2154 when ``crs``."""
    g = np.arange(0.25, 40, 0.5)
    gx, gy = [a.ravel() for a in np.meshgrid(g, g)]
    in_box = (gx >= 10) & (gx < 20) & (gy >= 20) & (gy < 30)
    gx, gy = gx[~in_box], gy[~in_box]
    b = np.arange(10.25, 20, 0.5)
    bx, by = [a.ravel() for a in np.meshgrid(b, b - 10 + 20)]
    x = np.r_[gx, bx] + 770000.0
    y = np.r_[gy, by] + 6277000.0
    z = np.r_[np.full(len(gx), 100.0), np.full(len(bx), 100.0 + box_h)]
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.array([770000.0, 6277000.0, 0.0])
    if crs:
        header.add_crs(CRS.from_epsg(2154))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.classification = np.r_[np.full(len(gx), 2), np.full(len(bx), 6 if classes else 1)].astype(np.uint8)
    las.write(str(path))
    return path


def test_synthetic_box_height_and_crs(tmp_path):
    c = load_las(_write(tmp_path / "box.las"), res=1.0)
    assert c.crs == "EPSG:2154" and c.res == 1.0 and c.origin == (770000.0, 6277000.0)
    assert c.shape == (40, 40)
    box = np.zeros(c.shape, bool)
    box[20:30, 10:20] = True  # rows grow north: y 20..30 m
    np.testing.assert_allclose(c.hag[box], 6.0, atol=0.1)
    assert (c.labels[box] == BUILDING).all() and (c.labels[~box] != BUILDING).all()
    assert c.building_id.max() == 1 and (c.building_id[box] == 1).all()
    np.testing.assert_allclose(c.hag[~box], 0.0, atol=0.1)


def test_synthetic_without_crs_refused_unless_allowed(tmp_path):
    p = _write(tmp_path / "nocrs.laz", crs=False)
    with pytest.raises(CityImportError, match="no CRS"):
        load_las(p)
    c = load_las(p, allow_no_crs=True)
    assert c.crs == "" and any("no CRS" in n for n in c.notes)


def test_several_files_as_a_list_and_a_folder(tmp_path):
    a = _write(tmp_path / "a.las")
    c1 = load_las([a, a])
    c2 = load_las(tmp_path)
    assert c1.shape == c2.shape == (40, 40) and len(c1.sources) == 2


def test_no_ground_and_empty_refused(tmp_path):
    p = tmp_path / "noground.las"
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_crs(CRS.from_epsg(2154))
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.array([1.0, 2.0]), np.array([1.0, 2.0]), np.array([5.0, 6.0])
    las.classification = np.array([6, 6], np.uint8)
    las.write(str(p))
    with pytest.raises(CityImportError, match="no ground"):
        load_las(p)
    e = tmp_path / "empty.las"
    las = laspy.LasData(header)
    las.write(str(e))
    with pytest.raises(CityImportError, match="no points"):
        load_las(e)


@pytest.mark.skipif(not os.path.isdir(MONT), reason=f"shared Montpellier LiDAR HD tiles not present ({MONT})")
def test_montpellier_six_tiles():
    c = load_las(MONT, res=1.0)
    assert len(c.sources) == 6 and c.crs == "EPSG:2154"
    assert c.shape == (100, 150) and c.origin == (770500.0, 6277500.0)
    b = c.labels == BUILDING
    assert 0.2 < b.mean() < 0.4  # measured 27%
    lo, hi = np.percentile(c.hag[b], [5, 95])
    assert 2.0 < lo and hi < 30.0  # mid-rise buildings
    assert c.building_id.max() >= 5
    assert np.nanmax(c.hag) < 40


@pytest.mark.skipif(not os.path.exists(AUTZEN), reason=f"shared Autzen LiDAR not present ({AUTZEN})")
def test_autzen_feet_converted_to_metres():
    c = load_las(AUTZEN, res=3.0)
    assert any("foot" in n and "metres" in n for n in c.notes)
    assert c.crs.startswith("PROJCRS") and "Lambert" in c.crs  # no EPSG code: the WKT is kept
    assert c.shape[1] * 3.0 == pytest.approx(360, abs=6)  # 360 m wide, not 1177 (feet)
    high = c.hag[c.hag >= 2.5]
    assert 3.0 < np.median(high) < 10.0  # houses and trees in metres (feet would be 10-33)
    b = c.labels == BUILDING
    assert b.any() and np.median(c.hag[b]) < 12.0
