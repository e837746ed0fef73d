"""``vgf map``'s sub-commands parse into their typed configs (the integration tests fly them); the
GeoTIFF and npz files ``vgf map get`` writes, with the map's CRS; priors not in metres refused."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio

from common.configcli import parse_config
from common.geotiff import check_metric_crs, read_geotiff, write_geotiff
from proto import HeightMap
from services.mapper.persist import load_prior_file
from services.maptools import GetCommand, GoalCommand, PriorCommand, main_map, save_geotiff, save_npz


def test_goal_takes_the_drone_and_three_numbers_negative_ones_too():
    g = parse_config(GoalCommand, ["d1", "120", "-40", "20", "--goal-id", "3", "--resend-s", "0.5"])
    assert (g.drone, g.x, g.y, g.z, g.goal_id, g.resend_s) == ("d1", 120.0, -40.0, 20.0, 3, 0.5)


def test_prior_and_get_options():
    p = parse_config(PriorCommand, ["d2", "prior.npz", "--prior-id", "7", "--connect", "tcp/10.0.0.2:7447"])
    assert (p.drone, p.file, p.prior_id, p.connect) == ("d2", "prior.npz", 7, "tcp/10.0.0.2:7447")
    assert parse_config(PriorCommand, ["d2", "prior.npz"]).prior_id is None
    g = parse_config(GetCommand, ["d1", "--png", "m.png", "--region", "r0=0;c0=0;h=5;w=5"])
    assert (g.png, g.npz, g.region, g.timeout) == ("m.png", "", "r0=0;c0=0;h=5;w=5", 5.0)


@pytest.mark.parametrize(
    "argv",
    [
        ["goal", "bad id!", "1", "2", "3"],
        ["goal", "d1", "1", "2"],
        ["prior", "d1"],
        ["get", "d1", "--count", "2"],
    ],
)
def test_bad_commands_exit_2_before_any_session(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main_map(argv)
    assert info.value.code == 2 and "error" in capsys.readouterr().err


def test_no_or_unknown_sub_command_prints_the_usage(capsys):
    assert main_map([]) == 2 and main_map(["--help"]) == 0 and main_map(["what"]) == 2
    assert "usage: vgf map {get,watch,prior,goal}" in capsys.readouterr().out


# --- GeoTIFF and CRS: what `vgf map get --tif` writes and what `vgf map prior` refuses -------------

UTM33 = "EPSG:32633"


def refined_map(crs: str | None = UTM33) -> HeightMap:
    h = np.arange(20, dtype=np.float32).reshape(4, 5)
    h[0, 0] = np.nan
    conf = np.linspace(0, 1, 20, dtype=np.float32).reshape(4, 5)
    return HeightMap(
        drone_id="d1", version=3, x0=500010.0, y0=5500020.0, res=2.0, heights=h, confidence=conf, crs=crs
    )


def test_the_tif_has_height_and_confidence_bands_the_crs_and_the_bounds(tmp_path):
    hm = refined_map()
    save_geotiff(hm, tmp_path / "m.tif")
    with rasterio.open(tmp_path / "m.tif") as ds:
        assert ds.crs.to_epsg() == 32633 and ds.count == 2
        assert ds.descriptions == ("height", "confidence")
        assert tuple(ds.bounds) == (500010.0, 5500020.0, 500020.0, 5500028.0)  # x0 + W res, y0 + H res
        assert ds.res == (2.0, 2.0)
        heights, conf = ds.read(1), ds.read(2)
    np.testing.assert_array_equal(heights[::-1], hm.heights)  # north-up: the first row is the north edge
    np.testing.assert_array_equal(conf[::-1], hm.confidence)
    back = read_geotiff(str(tmp_path / "m.tif"))  # and the file is a prior again, with its CRS
    assert (back.crs, back.origin, back.res) == (UTM33, (500010.0, 5500020.0), 2.0)
    np.testing.assert_array_equal(back.heights, hm.heights)


def test_a_map_without_crs_writes_a_tif_without_one(tmp_path):
    save_geotiff(refined_map(crs=None), tmp_path / "m.tif")
    with rasterio.open(tmp_path / "m.tif") as ds:
        assert ds.crs is None and ds.count == 2


def test_the_npz_keeps_the_crs_for_a_prior_again(tmp_path):
    save_npz(refined_map(), tmp_path / "m.npz")
    g = load_prior_file(tmp_path / "m.npz")
    assert g.crs == UTM33 and g.origin == (500010.0, 5500020.0)


@pytest.mark.parametrize("crs", ["", UTM33, "EPSG:32633+5773", 'LOCAL_CS["site",UNIT["metre",1]]'])
def test_metric_crss_pass(crs):
    check_metric_crs(crs)


@pytest.mark.parametrize(
    "crs, reason",
    [
        ("EPSG:4326", "geographic"),
        ("OGC:CRS84", "geographic"),
        ("EPSG:2263", "foot"),
        ("EPSG:99999999", "not understood"),
    ],
)
def test_non_metric_crss_are_refused(crs, reason):
    with pytest.raises(ValueError, match=reason):
        check_metric_crs(crs)


def test_a_prior_in_degrees_is_refused_before_any_session(tmp_path, capsys):
    write_geotiff(tmp_path / "wgs84.tif", np.ones((4, 4), np.float32), (13.0, 52.0), 0.001, crs="EPSG:4326")
    assert main_map(["prior", "d1", str(tmp_path / "wgs84.tif"), "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "geographic (degrees)" in capsys.readouterr().err
