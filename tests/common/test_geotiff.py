import os

import numpy as np
import pytest
import rasterio
import tifffile
from rasterio.transform import Affine

from common import geotiff as G

HAG = os.path.join(
    os.path.dirname(__file__), "..", "..", "..", "shared", "data", "real", "alexandria_ndsm", "hag.tif"
)
HAG = os.path.normpath(HAG)
"""The shared Alexandria height-above-ground raster (absent: those tests skip and say so)."""


@pytest.mark.skipif(not os.path.exists(HAG), reason="shared Alexandria data not present")
def test_alexandria_hag():
    g = G.read_geotiff(HAG)
    raw = tifffile.imread(HAG)
    assert g.heights.shape == raw.shape == (259, 283)
    assert g.res == 2.0
    assert g.origin == (321498.0, 4298018.0 - 259 * 2.0)  # tiepoint is the north-west corner
    assert g.crs == "EPSG:26918"  # NAD83 / UTM zone 18N
    np.testing.assert_array_equal(g.heights[::-1][raw != -9999], raw[raw != -9999])  # rows flipped
    assert 30 < np.nanmax(g.heights) < 80 and np.nanmin(g.heights) >= 0


def test_synthetic_geotiff_nodata_and_origin(tmp_path):
    h = np.arange(12, dtype=np.float32).reshape(3, 4)
    h[0, 1] = -9999
    path = str(tmp_path / "t.tif")
    extratags = [
        (33550, "d", 3, (0.5, 0.5, 0.0), False),
        (33922, "d", 6, (0.0, 0.0, 0.0, 1000.0, 2000.0, 0.0), False),
        (42113, "s", 0, "-9999", False),
    ]
    tifffile.imwrite(path, h, extratags=extratags)
    g = G.read_geotiff(path)
    assert g.res == 0.5 and g.origin == (1000.0, 2000.0 - 1.5)
    assert np.isnan(g.heights[2, 1]) and np.isnan(g.heights).sum() == 1
    assert g.heights[0, 0] == 8.0  # the southern row comes first


def test_not_a_geotiff(tmp_path):
    path = str(tmp_path / "plain.tif")
    tifffile.imwrite(path, np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError):
        G.read_geotiff(path)


def test_written_geotiff_reads_back_with_its_georeference(tmp_path):
    h = np.arange(20, dtype=np.float32).reshape(4, 5)
    h[1, 2] = np.nan
    path = tmp_path / "w.tif"
    G.write_geotiff(path, h, (500.0, -30.0), 2.5)
    g = G.read_geotiff(str(path))
    assert g.res == 2.5 and g.origin == (500.0, -30.0)
    np.testing.assert_array_equal(g.heights, h)  # NaN in the same cell; rows grow north both ways


def test_written_geotiff_keeps_its_crs(tmp_path):
    path = tmp_path / "c.tif"
    G.write_geotiff(path, np.ones((2, 3), np.float32), (770500.0, 6277500.0), 0.5, crs="EPSG:2154")
    g = G.read_geotiff(str(path))
    assert g.crs == "EPSG:2154" and g.origin == (770500.0, 6277500.0) and g.res == 0.5
    G.write_geotiff(path, np.ones((2, 3), np.float32), (0.0, 0.0), 1.0)
    assert G.read_geotiff(str(path)).crs == ""


def test_rotated_raster_is_refused(tmp_path):
    path = tmp_path / "rot.tif"
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        height=2,
        width=2,
        count=1,
        dtype="float32",
        transform=Affine(1.0, 0.2, 0.0, 0.2, -1.0, 10.0),
        crs="EPSG:2154",
    ) as ds:
        ds.write(np.zeros((2, 2), np.float32), 1)
    with pytest.raises(ValueError, match="rotated"):
        G.read_geotiff(str(path))
