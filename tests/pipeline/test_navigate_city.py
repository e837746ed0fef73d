"""Table 3 over the user's city given by path (``pipeline.navigate --city NAME=PATH``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.geotiff import write_geotiff
from pipeline import navigate as N
from sim import city as C

BLOCKS = [(10, 10, 15, 25.0), (60, 20, 12, 18.0), (30, 60, 20, 35.0), (70, 70, 14, 12.0)]
"""(row, col, side, height m) of the town's buildings, in 2 m cells."""


@pytest.fixture()
def town(tmp_path, monkeypatch):
    """A 200 m x 200 m height-above-ground GeoTIFF at 2 m with four buildings."""
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    h = np.zeros((100, 100), np.float32)
    for r, c, s, z in BLOCKS:
        h[r : r + s, c : c + s] = z
    path = tmp_path / "town.tif"
    write_geotiff(path, h, (500000.0, 4000000.0), 2.0, "EPSG:32633")
    return path


def test_navigate_flies_episodes_over_a_city_given_by_path(town, tmp_path):
    out = tmp_path / "run"
    argv = ["--city", f"town={town}", "--methods", "true_map", "prior", "--episodes", "3", "--cities", "1"]
    argv += ["--altitudes", "20", "--dist-m", "60", "150", "--out", str(out), "--json", str(out / "t.json")]
    assert N.main(argv) == 0
    doc = json.loads((out / "t.json").read_text())
    by = {(r["method"], r["style"]): r for r in doc["rows"]}
    assert by[("true_map", "town")]["episodes"] == 3
    assert by[("true_map", "town")]["success"] == 3  # the true map always gets there
    assert by[("prior", "town")]["episodes"] == 3
    assert doc["config"]["styles"] == ["town"]  # --city alone: the city is what is flown
    city = doc["config"]["cities"]["town"]
    assert city["kind"] == "raster" and city["map_res"] == 2.0 and city["shape"] == [100, 100]
    assert city["sha256"] == C.file_sha256(str(town)) and city["crs"] == "EPSG:32633"
    assert "| method | town | outdoor all |" in (out / "table3.md").read_text()


def test_a_city_is_a_style_the_styles_may_name(town):
    cfg = N.NavigateConfig(city=[f"town={town}"], styles=["town", "sprawl_blocks"])
    assert cfg.styles == ["town", "sprawl_blocks"]
    e = C.EXTERNAL_STYLES["town"]
    assert e["kind"] == "raster" and e["path"] == str(town)
    tasks = N.plan_tasks(cfg.styles, [20.0], 2, 1, indoor=False)
    assert [t[0] for t in tasks] == ["town", "town", "sprawl_blocks", "sprawl_blocks"]
    cfg = N.NavigateConfig(city=[f"town={town}"], city_load=N.CityLoad(res=4.0))
    assert C.EXTERNAL_STYLES["town"]["options"]["res"] == 4.0
    assert C.generate("town", 0).nav_res == 4.0  # imported at the asked resolution
    with pytest.raises(ValueError, match="unknown"):
        N.NavigateConfig(styles=["not_a_city"])
    with pytest.raises(ValueError, match="NAME=PATH"):
        N.NavigateConfig(city=[str(town)])
    with pytest.raises(FileNotFoundError):
        N.NavigateConfig(city=[f"gone={town}.missing.tif"])
