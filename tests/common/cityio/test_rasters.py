"""GeoTIFF rasters -> CityRaster (common.cityio.rasters)."""

import json
import os

import numpy as np
import pytest

from common.cityio import BUILDING, CityImportError
from common.cityio.rasters import load_raster
from common.geotiff import read_geotiff, write_geotiff

REAL = os.path.normpath(
    os.path.join(os.path.dirname(__file__), "..", "..", "..", "..", "shared", "data", "real")
)
ALEX = os.path.join(REAL, "alexandria_ndsm")
MONT = os.path.join(REAL, "montpellier_lidarhd", "rasters")
needs_alex = pytest.mark.skipif(
    not os.path.isdir(ALEX), reason=f"shared Alexandria nDSM not present ({ALEX})"
)


def _box(tmp_path, name="hag.tif", base=0.0, crs="EPSG:32631"):
    h = np.full((20, 30), base, np.float32)
    h[5:10, 5:15] += 8.0
    p = tmp_path / name
    write_geotiff(p, h, (500000.0, 4000000.0), 1.0, crs=crs)
    return p, h


def test_hag_box(tmp_path):
    p, h = _box(tmp_path)
    c = load_raster(p)
    assert c.crs == "EPSG:32631" and c.origin == (500000.0, 4000000.0) and c.res == 1.0
    np.testing.assert_array_equal(c.hag, h)
    assert (c.labels[5:10, 5:15] == BUILDING).all() and c.building_id.max() == 1


def test_dsm_with_dtm_and_a_dsm_alone(tmp_path):
    dsm, _ = _box(tmp_path, "dsm.tif", base=50.0)
    dtm = tmp_path / "dtm.tif"
    write_geotiff(dtm, np.full((20, 30), 50.0, np.float32), (500000.0, 4000000.0), 1.0, crs="EPSG:32631")
    c = load_raster(dsm, dtm=dtm)
    assert c.hag[7, 7] == 8.0 and c.hag[0, 0] == 0.0 and "same grid" in c.notes[0]
    with pytest.raises(CityImportError, match="looks like a DSM: pass dtm="):
        load_raster(dsm)
    coarse = tmp_path / "dtm2.tif"
    write_geotiff(coarse, np.full((10, 15), 50.0, np.float32), (500000.0, 4000000.0), 2.0, crs="EPSG:32631")
    c = load_raster(dsm, dtm=coarse)
    assert "resampled" in c.notes[0] and abs(c.hag[7, 7] - 8.0) < 1e-4


def test_errors(tmp_path):
    p, _ = _box(tmp_path, crs=None)
    with pytest.raises(CityImportError, match="no CRS"):
        load_raster(p)
    assert load_raster(p, allow_no_crs=True).crs == ""
    nod = tmp_path / "nan.tif"
    write_geotiff(nod, np.full((4, 4), np.nan, np.float32), (0.0, 0.0), 1.0, crs="EPSG:32631")
    with pytest.raises(CityImportError, match="no-data"):
        load_raster(nod)


def test_resample_keeps_the_top_and_footprints(tmp_path):
    p, _ = _box(tmp_path)
    c = load_raster(p, res=2.0)
    assert c.shape == (10, 15) and c.hag.max() == 8.0 and "max" in c.notes[0]
    fp = tmp_path / "fp.geojson"
    ring = [[500005.0, 4000005.0], [500010.0, 4000005.0], [500010.0, 4000010.0], [500005.0, 4000010.0]]
    ring2 = [[500010.0, 4000005.0], [500015.0, 4000005.0], [500015.0, 4000010.0], [500010.0, 4000010.0]]
    crs = {"type": "name", "properties": {"name": "EPSG:32631"}}
    feats = [
        {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [r + r[:1]]}}
        for r in (ring, ring2)
    ]
    fp.write_text(json.dumps({"type": "FeatureCollection", "crs": crs, "features": feats}))
    c = load_raster(p, footprints=fp)
    assert c.building_id.max() == 2 and c.building_id[7, 7] == 1 and c.building_id[7, 12] == 2
    assert (c.labels[5:10, 5:15] == BUILDING).all() and (c.labels == BUILDING).sum() == 50


@needs_alex
def test_alexandria_hag_and_dsm_dtm_with_footprints():
    c = load_raster(os.path.join(ALEX, "hag.tif"))
    g = read_geotiff(os.path.join(ALEX, "hag.tif"))
    assert c.crs == "EPSG:26918" and c.origin == g.origin and c.res == 2.0
    np.testing.assert_array_equal(c.hag, g.heights)
    d = load_raster(
        os.path.join(ALEX, "dsm.tif"),
        dtm=os.path.join(ALEX, "dtm.tif"),
        footprints=os.path.join(ALEX, "buildings.geojson"),
    )
    assert d.building_id.max() == 84 and (d.labels == BUILDING).sum() == 6402  # reprojected from lon/lat
    assert any("reprojected" in n for n in d.notes)
    with pytest.raises(CityImportError, match="looks like a DSM"):
        load_raster(os.path.join(ALEX, "dsm.tif"))


@pytest.mark.skipif(not os.path.isdir(MONT), reason=f"shared Montpellier rasters not present ({MONT})")
def test_montpellier_dhm():
    c = load_raster(os.path.join(MONT, "DHM_test_data_77055_627760_LA93_IGN69_50CM.tif"))
    assert c.crs == "EPSG:2154" and c.shape == (100, 100) and c.res == 0.5
    assert c.origin == (770549.75, 6277550.25)
    assert 15 < np.nanmax(c.hag) < 20 and np.isnan(c.hag).sum() == 7
