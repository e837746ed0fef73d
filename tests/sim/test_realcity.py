"""A renderable city from a user's city (``sim.realcity.city_from_raster``) or a plain height raster
(``city_from_height_map``), and GeoTIFFs through common.cityio (``city_from_geotiff``)."""

import os

import numpy as np
import pytest

from common import cityio
from common import geotiff as G
from sim import city as C
from sim import flight as F
from sim import render as R
from tests.common.test_geotiff import HAG


def labelled_raster(res: float = 2.0) -> cityio.CityRaster:
    """100 x 100 cells: two buildings with ids 7 and 3, one building part without an id, a wood, a river
    row and a no-data corner."""
    h = np.zeros((100, 100), np.float32)
    lab = np.zeros((100, 100), np.uint8)
    bid = np.zeros((100, 100), np.int32)
    for r, c, s, z, i in [(10, 10, 20, 25.0, 7), (60, 60, 15, 12.0, 3), (40, 70, 8, 9.0, 0)]:
        h[r : r + s, c : c + s] = z
        lab[r : r + s, c : c + s] = cityio.BUILDING
        bid[r : r + s, c : c + s] = i
    h[70:90, 10:25] = 6.0
    lab[70:90, 10:25] = cityio.VEGETATION
    lab[0:3, :] = cityio.WATER
    h[95:, 95:] = np.nan
    return cityio.CityRaster(h, lab, bid, (500000.0, 4000000.0), res, "EPSG:32633", ["synthetic"])


def test_city_from_raster_keeps_the_sources_labels_and_buildings():
    r = labelled_raster()
    c = C.city_from_raster(r, seed=1, style="mytown")
    assert c.style == "mytown" and c.nav_res == 2.0 and c.res == 0.5 and c.origin == (0.0, 0.0)
    assert c.size_m == (200.0, 200.0)
    hm = c.height_map()
    assert hm.shape == (100, 100)
    np.testing.assert_array_equal(hm, np.nan_to_num(r.hag))  # no-data -> 0 m, heights kept
    k = 4  # fine cells per map cell
    sem = c.semantic[::k, ::k]
    inst = c.instance[::k, ::k]
    assert (sem[r.labels == cityio.BUILDING] == C.BUILDING).all()
    assert (sem[r.labels == cityio.VEGETATION] == C.TREE).all()
    assert (sem[r.labels == cityio.WATER] == C.WATER).all()
    assert set(np.unique(sem[r.labels == cityio.GROUND])) <= {C.ROAD, C.PLAZA}
    # three buildings: ids 3 and 7 in order, the part without an id its own instance
    assert c.instance.max() == 3 and len(c.colors) == 4 and len(c.material) == 4
    assert inst[60, 60] == 1 and inst[10, 10] == 2 and inst[40, 70] == 3
    assert (inst[r.labels != cityio.BUILDING] == 0).all()
    with pytest.raises(ValueError, match="render_res"):
        C.city_from_raster(r, render_res=0.3)


def test_city_from_raster_is_seeded_only_in_its_colours():
    a = C.city_from_raster(labelled_raster(), seed=0)
    b = C.city_from_raster(labelled_raster(), seed=0)
    d = C.city_from_raster(labelled_raster(), seed=5)
    np.testing.assert_array_equal(a.colors, b.colors)
    np.testing.assert_array_equal(a.heights, d.heights)
    assert not np.array_equal(a.colors, d.colors)


def _dsm_like(tmp_path, h):
    """``h`` lifted 30 m (no cell near the ground: a DSM, not a height above ground)."""
    path = tmp_path / "dsm.tif"
    G.write_geotiff(path, h + 30.0, (300000.0, 5000000.0), 2.0, "EPSG:32632")
    return path


def test_a_geotiff_goes_through_cityio(tmp_path):
    h = np.zeros((60, 80), np.float32)
    h[10:30, 10:30] = 20.0
    h[35:50, 45:70] = 12.0
    path = tmp_path / "hag.tif"
    G.write_geotiff(path, h, (300000.0, 5000000.0), 2.0, "EPSG:32632")
    assert isinstance(C.read_city(str(path)), cityio.CityRaster)  # the importer, not a plain raster read
    with pytest.raises(cityio.CityImportError, match="DSM"):  # a DSM given as a HAG: refused
        C.read_city(str(_dsm_like(tmp_path, h)))
    c = C.city_from_geotiff(str(path), style="t")
    assert c.height_map().shape == (60, 80) and c.nav_res == 2.0
    np.testing.assert_allclose(c.height_map(), h, atol=1e-6)
    assert c.instance.max() == 2  # two flat blocks: two buildings
    assert (c.semantic[::4, ::4][h > 0] == C.BUILDING).all()


@pytest.mark.skipif(not os.path.exists(HAG), reason="shared Alexandria data not present")
def test_alexandria_can_be_flown_and_rendered():
    c = C.city_from_geotiff(HAG)
    assert c.height_map().shape == (259, 283)
    np.testing.assert_allclose(c.height_map(), np.nan_to_num(G.read_geotiff(HAG).heights), atol=1e-6)
    assert c.instance.max() > 20
    fl = F.sequence(c, 0, T=2, sub=4, margin_m=40.0)
    assert F.is_free(c, fl)
    rgb, depth = R.render(c, fl.frame_poses[-1], width=64, height=64)
    assert np.isfinite(depth).mean() > 0.3 and rgb.std() > 10


def test_a_small_city_is_set_in_open_ground_and_hosts_flights():
    """A 100 m tile (50 x 50 cells of 2 m) would host no flight with its 60 m border margin: it is set
    in flat ground to MIN_SIDE_M a side, centred, its cells keeping their coordinates and heights."""
    from sim.realcity import MIN_SIDE_M, pad_to_side

    r = labelled_raster()
    small = cityio.CityRaster(
        r.hag[:50, :50], r.labels[:50, :50], r.building_id[:50, :50], r.origin, r.res, r.crs
    )
    big = pad_to_side(small, MIN_SIDE_M)
    n = int(MIN_SIDE_M / r.res)
    assert big.hag.shape == (n, n) and pad_to_side(big, MIN_SIDE_M) is big
    p = (n - 50) // 2
    assert big.origin == (r.origin[0] - p * r.res, r.origin[1] - p * r.res)
    np.testing.assert_array_equal(big.hag[p : p + 50, p : p + 50], np.nan_to_num(small.hag))
    assert np.all(big.hag[:p] == 0) and np.all(big.labels[:p] == cityio.GROUND)
    assert int((big.building_id == 7).sum()) == int((small.building_id == 7).sum()) == 400
    city = C.city_from_raster(small, seed=1, style="tile", min_side_m=MIN_SIDE_M)
    assert city.size_m == (MIN_SIDE_M, MIN_SIDE_M)
    flights = [F.sequence(city, s) for s in range(3)]
    assert all(F.is_free(city, f, v_margin=2.0) for f in flights)
    with pytest.raises(F.FlightError):
        F.sequence(C.city_from_raster(small, seed=1, style="tile"), 0)
