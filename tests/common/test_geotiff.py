import os

import numpy as np
import pytest
import tifffile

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
    assert "UTM zone 18N" in g.crs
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
