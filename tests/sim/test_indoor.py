"""The indoor layout families (sim/indoor_layouts.py): determinism, connected corridors, clutter
heights around the 0.5 m flight plane, disturbances, flights, the split."""

import hashlib

import numpy as np
import pytest
from scipy import ndimage

from sim import city as C
from sim.disturb import INDOOR_TOL_M, disturb_city, wrong_share
from sim.flight import is_free, sequence
from sim.indoor_layouts import CLUTTER, LOW_MAX_M

FAMILIES = C.INDOOR_FAMILIES
SEEDS = (0, 1, 2, 9000)
FLIGHT_M = 0.5
CLEAR_M = 0.1  # the planner's indoor vertical clearance: obstacles are cells above 0.4 m


def _digest(c: C.City) -> str:
    h = hashlib.sha256()
    for a in (c.heights, c.semantic, c.instance, c.colors, c.graph_nodes, c.graph_edges):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((c.ceiling, c.style, c.seed)).encode())
    return h.hexdigest()


def test_indoor_styles_registered_and_split():
    assert set(FAMILIES) <= set(C.INDOOR_STYLES) and "indoor" in C.INDOOR_STYLES
    assert set(C.INDOOR_TRAIN_STYLES) == set(C.INDOOR_VAL_STYLES) == set(FAMILIES)
    assert set(C.INDOOR_TEST_STYLES) == set(FAMILIES) | {"indoor"}  # the first floor plan: test only
    assert "indoor" not in C.INDOOR_TRAIN_STYLES
    assert not set(C.INDOOR_STYLES) & set(C.OUTDOOR_STYLES)


@pytest.mark.parametrize("style", FAMILIES)
def test_deterministic_in_style_and_seed(style):
    a, b = C.generate(style, 3), C.generate(style, 3)
    assert _digest(a) == _digest(b)
    assert len({_digest(C.generate(style, s)) for s in (3, 4, 5)}) == 3
    assert a.indoor and a.nav_res == C.INDOOR_NAV_RES and a.height_map().shape == (128, 128)


def test_first_floor_plan_unchanged():
    """``indoor`` keeps its old generator (Table 3's earlier indoor column was flown on it)."""
    c = C.generate("indoor", 4)
    assert c.ceiling == pytest.approx(C.INDOOR_CEILING_M)
    assert (c.semantic == C.WALL).any() and (c.semantic == C.FURNITURE).any()


@pytest.mark.parametrize("style", FAMILIES)
@pytest.mark.parametrize("seed", SEEDS)
def test_corridors_connect_every_room(style, seed):
    """Every graph node (room centres, doors, corridor and aisle points) is in free space at 0.5 m,
    with the drone's 0.3 m radius, and all of them lie in one 8-connected free component of the true map."""
    c = C.generate(style, seed)
    hm = c.height_map()
    blocked = ndimage.binary_dilation(hm > FLIGHT_M - CLEAR_M, iterations=1)  # 0.25 m: the drone radius
    lab, _ = ndimage.label(~blocked, structure=np.ones((3, 3)))
    rc = np.floor(c.graph_nodes[:, ::-1] / c.nav_res).astype(int)
    ids = lab[rc[:, 0], rc[:, 1]]
    assert (ids > 0).all(), f"{(ids == 0).sum()} graph nodes in obstacles"
    assert len(np.unique(ids)) == 1, "the rooms are not all connected"
    # edges are straight free lines
    for a, b in c.graph_edges:
        t = np.linspace(0, 1, 40)[:, None]
        p = c.graph_nodes[a] * (1 - t) + c.graph_nodes[b] * t
        r, q = np.floor(p[:, 1] / c.nav_res).astype(int), np.floor(p[:, 0] / c.nav_res).astype(int)
        assert (hm[r, q] <= FLIGHT_M - CLEAR_M).all()
    assert len(c.graph_edges) >= 12


@pytest.mark.parametrize("style", FAMILIES)
def test_clutter_heights_straddle_the_flight_plane(style):
    """Clutter tops lie in the catalogue's range (0.12-2.6 m); each family has both pieces a 0.5 m flight
    passes over (<= 0.4 m) and pieces it must avoid (> 0.5 m)."""
    lo_min = min(v[0][0] for v in CLUTTER.values())
    hi_max = max(v[0][1] for v in CLUTTER.values())
    low = high = 0
    for seed in SEEDS:
        c = C.generate(style, seed)
        fur = c.semantic == C.FURNITURE
        ids = np.unique(c.instance[fur])
        tops = ndimage.maximum(c.heights, labels=c.instance, index=ids)
        assert len(ids) >= 10
        assert (tops >= lo_min - 1e-6).all() and (tops <= max(hi_max, 2.6) + 1e-6).all()
        low += int((tops <= LOW_MAX_M).sum())
        high += int((tops > FLIGHT_M).sum())
        walls = c.heights[c.semantic == C.WALL]
        assert walls.size and np.allclose(walls, c.ceiling)  # walls reach the ceiling
    assert low >= 4 and high >= 20, (low, high)


def test_ceilings_and_paints_vary():
    ceilings = {round(C.generate(s, k).ceiling, 2) for s in FAMILIES for k in range(3)}
    assert len(ceilings) >= 10 and min(ceilings) >= 2.5 and max(ceilings) <= 7.0
    paints = [tuple(C.generate("indoor_office", k).colors[1]) for k in range(6)]
    assert len(set(paints)) >= 4  # the outer wall paint differs from scene to scene


@pytest.mark.parametrize("style", FAMILIES)
@pytest.mark.parametrize("target", (0.1, 0.3, 0.6))
def test_disturbance_share(style, target):
    """Walls and furniture moved, resized, added, removed (0.5 m steps) until ``target`` of the cells are
    wrong by more than 0.2 m; the achieved share is within 2 points."""
    c = C.generate(style, 7)
    d = disturb_city(c, target, seed=11)
    share = wrong_share(d.prior, c.height_map(), INDOOR_TOL_M)
    assert share == pytest.approx(d.share)
    assert abs(share - target) < 0.02
    assert sum(d.counts[k] for k in ("translate", "delete", "create")) > 0


@pytest.mark.parametrize("style", FAMILIES)
def test_flights_at_half_a_metre(style):
    for seed in (0, 1):
        c = C.generate(style, seed)
        f = sequence(c, seed)
        assert f.altitude == pytest.approx(0.5)
        assert is_free(c, f, clearance=0.25, v_margin=0.05)


def test_dataset_train_seeds_avoid_the_test_cities():
    from pipeline.dataset import DatasetConfig, plan

    cfg = DatasetConfig(
        out="/tmp/unused",
        train_seqs=2000,
        val_seqs=400,
        test_seqs=0,
        window_cell=0.25,
        train_styles=C.INDOOR_TRAIN_STYLES,
        val_styles=C.INDOOR_VAL_STYLES,
        test_styles=C.INDOOR_TEST_STYLES,
        seed=1,
        progress=False,
    )
    seeds = {j.city_seed for j in plan(cfg)}
    assert len(seeds) == 240 and not seeds & set(C.INDOOR_TEST_SEEDS)
