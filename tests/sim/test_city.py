import dataclasses
import hashlib

import numpy as np
import pytest

from sim import city as C


def _digest(c: C.City) -> str:
    h = hashlib.sha256()
    for a in (c.heights, c.semantic, c.instance, c.colors, c.material, c.graph_nodes, c.graph_edges):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("style", C.STYLES)
def test_same_seed_same_bytes(style):
    size = None if style in C.INDOOR_STYLES else 128
    a, b = C.generate(style, 11, size_m=size), C.generate(style, 11, size_m=size)
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(C.generate(style, 12, size_m=size))
    assert a.heights.dtype == np.float32 and a.heights.min() >= 0.0
    assert a.semantic.shape == a.instance.shape == a.heights.shape


def test_split_is_a_partition_like_the_paper():
    assert len(C.TRAIN_STYLES) == 3 and len(C.TEST_STYLES) == 3
    groups = set(C.TRAIN_STYLES) | set(C.TEST_STYLES) | set(C.VAL_STYLES)
    assert groups == set(C.OUTDOOR_STYLES)
    assert not set(C.TRAIN_STYLES) & set(C.TEST_STYLES)
    assert not (set(C.TRAIN_STYLES) | set(C.TEST_STYLES)) & set(C.VAL_STYLES)
    assert len(C.OUTDOOR_STYLES) >= 7


def test_height_map_is_a_conservative_max_pool(small_city):
    hm = small_city.height_map(2.0)
    assert hm.shape == (small_city.shape[0] // 4, small_city.shape[1] // 4)
    assert hm.dtype == np.float32
    fine = small_city.heights
    r, c = 17, 23
    assert hm[r, c] == fine[4 * r : 4 * r + 4, 4 * c : 4 * c + 4].max()
    up = np.repeat(np.repeat(hm, 4, 0), 4, 1)
    assert np.all(up >= fine)
    assert small_city.height_map(1.0).shape == (fine.shape[0] // 2, fine.shape[1] // 2)
    with pytest.raises(ValueError):
        small_city.height_map(0.7)


def test_default_outdoor_city_is_one_km_at_two_metres():
    c = C.generate("skyscraper_cluster", 0)
    assert c.height_map().shape == (512, 512)
    assert c.res == 0.5 and c.nav_res == 2.0 and c.origin == (0.0, 0.0)


@pytest.mark.parametrize("style", ["highrise_grid", "downtown_mixed", "midrise_trees", "irregular_hills"])
def test_buildings_straddle_the_flight_band(style):
    s = C.height_stats(C.generate(style, 2, size_m=512))
    assert s["below"] > 0.1 and s["above"] > 0.1 and s["inside"] > 0.1
    assert s["n_buildings"] > 40


def test_instances_have_colours_and_varied_footprints(small_city):
    ids = np.unique(small_city.instance)
    assert ids[0] == 0 and ids[-1] < len(small_city.colors) == len(small_city.material)
    sem = small_city.semantic
    assert np.all(sem[small_city.instance > 0] == C.BUILDING)
    for k in (C.ROAD, C.MARKING, C.SIDEWALK, C.TREE, C.BUILDING):
        assert (sem == k).any(), C.SEMANTIC_NAMES[k]


def test_indoor_floor_plan():
    c = C.generate("indoor", 4)
    assert c.indoor and c.ceiling == pytest.approx(C.INDOOR_CEILING_M)
    assert c.res == pytest.approx(0.05) and c.nav_res == pytest.approx(0.25)
    hm = c.height_map()
    assert hm.shape == (128, 128)
    assert (c.semantic == C.WALL).any() and (c.semantic == C.FURNITURE).any()
    # walls above and furniture both below and above the 0.5 m flight height
    furn = c.heights[c.semantic == C.FURNITURE]
    assert (furn < 0.5).any() and (furn > 0.5).any()


def test_style_table_is_one_typed_keyword_only_entry_per_outdoor_style():
    assert tuple(C.STYLE_PARAMS) == C.OUTDOOR_STYLES
    assert all(isinstance(p, C.StyleParams) and p.modelled_on for p in C.STYLE_PARAMS.values())
    with pytest.raises(TypeError):  # named fields only: no 11 positional arguments to get out of order
        C.StyleParams("x", (60, 90), (45, 70), (14, 20), (18, 32), (0, 1), (0.3, 0.4, 0.3), 100, (1, 0, 0, 0))
    p = dataclasses.replace(C.STYLE_PARAMS["highrise_grid"], hmax=50)
    assert p.hmax == 50 and C.STYLE_PARAMS["highrise_grid"].hmax == 170


@pytest.mark.parametrize("style", C.OUTDOOR_STYLES)
def test_buildings_stay_below_the_style_hmax(style):
    """Heights above 30 m are drawn up to ``hmax``; a rooftop plant room adds at most 4.5 m."""
    c = C.generate(style, 0, size_m=256)
    assert 0 < c.heights[c.instance > 0].max() <= C.STYLE_PARAMS[style].hmax + 4.5
