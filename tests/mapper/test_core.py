"""Mapper core: pairing by seq, newest-first dropping, drones kept apart, priors, region queries."""

from __future__ import annotations

import numpy as np
import pytest

from common.configcli import parse_config
from common.window import WindowSpec, window_sampled_cells
from services.mapper.__main__ import build_core
from services.mapper.config import MapperConfig
from services.mapper.core import (
    EmptyMapSpec,
    MapperCore,
    Moment,
    PairCache,
    parse_query_params,
    parse_region,
)
from services.mapper.fusion import FusionParams
from services.mapper.gridmap import GridMap
from tests.mapper.test_fusion import ConstBackend

SPEC = WindowSpec(size=8, cell=2.0)
IMG = np.zeros((224, 224, 3), np.uint8)


def _counters() -> dict[str, int]:
    return {}


# --- PairCache ----------------------------------------------------------------------------------


def test_pairs_in_either_order():
    c, k = PairCache(), _counters()
    assert not c.add_frame(1, "f1", 0.0, k)
    assert c.add_keypoints(1, "k1", k)
    assert c.add_keypoints(2, "k2", k) is False
    assert c.add_frame(2, "f2", 0.0, k)
    assert k["pairs"] == 2
    assert c.pop_newest(k) == (2, "f2", "k2")
    assert k["dropped_superseded"] == 1  # pair 1 was older than the one processed
    assert c.pop_newest(k) is None


def test_newest_pair_wins_and_the_rest_is_counted():
    c, k = PairCache(capacity=8), _counters()
    for s in range(5):
        c.add_frame(s, f"f{s}", 0.0, k)
        c.add_keypoints(s, f"k{s}", k)
    c.add_frame(7, "f7", 0.0, k)  # unpaired, newer: stays
    c.add_frame(3, "dup", 0.0, k)  # not stale yet (nothing processed)
    seq, frame, kp = c.pop_newest(k)
    assert (seq, frame, kp) == (4, "f4", "k4")
    assert k["dropped_superseded"] == 4
    # anything at or below the processed seq is stale from now on
    assert k["frames_unpaired_dropped"] == 1  # "dup": below the pair handed out, never to be used
    assert not c.add_keypoints(3, "late", k)
    assert k["keypoints_stale"] == 1 and "dropped_stale" not in k  # frames only
    assert not c.add_frame(2, "late", 0.0, k)
    assert k["dropped_stale"] == 1
    assert c.add_keypoints(7, "k7", k)
    assert c.pop_newest(k)[0] == 7


def test_cache_is_bounded():
    c, k = PairCache(capacity=4), _counters()
    for s in range(10):
        c.add_frame(s, s, 0.0, k)
    assert len(c) == 4
    assert k["evicted_unpaired"] == 6 and k["frames_unpaired_dropped"] == 6
    assert not c.add_keypoints(0, "k0", k)  # its frame was evicted
    assert c.add_keypoints(9, "k9", k)


def test_after_a_pair_older_seqs_are_stale_until_the_cache_is_cleared():
    """Restarts are the runtime's epoch rule: the node clears the cache on a new epoch."""
    c, k = PairCache(), _counters()
    c.add_frame(100, "f", 0.0, k)
    c.add_keypoints(100, "k", k)
    c.pop_newest(k)
    assert c.add_frame(0, "f0", 0.0, k) is False and k["dropped_stale"] == 1
    c.clear()
    assert c.add_frame(0, "f0", 0.0, k) is False
    assert c.add_keypoints(0, "k0", k)


def test_keypoints_from_another_time_are_not_paired():
    c, k = PairCache(match=lambda f, kp: f[1] == kp[1]), _counters()
    c.add_frame(5, ("f5", 1.0), 0.0, k)
    assert not c.add_keypoints(5, ("k5", 9.0), k)  # same seq, other stamp: dropped
    assert k["keypoints_mismatched"] == 1
    assert c.add_keypoints(5, ("k5", 1.0), k)
    assert c.pop_newest(k) == (5, ("f5", 1.0), ("k5", 1.0))


def test_frame_without_keypoints_after_timeout():
    c, k = PairCache(), _counters()
    c.add_frame(1, "f1", now=0.0, counters=k)
    assert c.pop_newest(k, now=0.1, unpaired_after_s=0.5) is None
    assert c.has_ready(now=0.6, unpaired_after_s=0.5)
    assert c.pop_newest(k, now=0.6, unpaired_after_s=0.5) == (1, "f1", None)
    assert k["unpaired_no_keypoints"] == 1


# --- MapperCore -------------------------------------------------------------------------------------


def _core(**kw) -> MapperCore:
    return MapperCore(FusionParams(window=SPEC), n_keypoints=6, **kw)


def _prior(value: float = 5.0) -> GridMap:
    return GridMap.from_prior(np.full((40, 40), value, np.float32), (0.0, 0.0), 2.0)


def test_invalid_drone_ids_are_rejected_and_counted():
    core = _core()
    for bad in ["", "a/b", "*", "status", "x" * 65, "dr one"]:
        assert core.drone(bad) is None
        assert not core.on_frame(bad, 1, "f", 0.0)
    assert core.service_counters["rejected_drone_id"] == 12
    assert core.drones == {}
    assert core.drone("drone-1.a") is not None


def test_a_full_mapper_evicts_the_least_recently_active_idle_drone():
    core = _core(max_drones=2)
    assert core.drone("a") and core.drone("b")
    core.drone("b")  # b was active since a
    assert core.drone("c") is not None  # a new drone is never locked out
    assert sorted(core.drones) == ["b", "c"]
    assert core.counters()["drones_evicted"] == 1 and core.counters()["rejected_drone_id"] == 0


def test_drone_a_never_changes_drone_b():
    core = _core()
    core.set_map("a", _prior(5.0))
    core.set_map("b", _prior(5.0))
    b_before = core.drones["b"].map.copy()
    core.on_frame("a", 1, "fa", 0.0)
    core.on_keypoints("a", 1, "ka")
    st, seq, frame, kp = core.next_pair()
    assert st.drone_id == "a" and frame == "fa"
    res = core.run(st, Moment(seq=seq, pose=(40.0, 40.0, 0.0), image=IMG), ConstBackend(20.0, w=SPEC.size))
    assert res is not None and res.tile is not None
    a, b = core.drones["a"].map, core.drones["b"].map
    assert a.version == 1 and np.nanmax(a.heights) > 5.0
    np.testing.assert_array_equal(b.heights, b_before.heights)
    np.testing.assert_array_equal(b.weight, b_before.weight)
    assert b.version == b_before.version
    assert core.drones["a"].counters["processed"] == 1 and core.drones["b"].counters["processed"] == 0
    # b's pairing is separate too: the same seq for b is a fresh pair
    assert not core.on_frame("b", 1, "fb", 0.0)
    assert core.on_keypoints("b", 1, "kb")


def test_round_robin_over_drones():
    core = _core()
    for d in ("a", "b"):
        for s in (1, 2):
            core.on_frame(d, s, f"{d}{s}", 0.0)
            core.on_keypoints(d, s, "k")
    got = [core.next_pair()[0].drone_id for _ in range(2)]
    assert sorted(got) == ["a", "b"]
    assert core.next_pair() is None


def test_no_map_without_prior_unless_an_empty_map_is_configured():
    core = _core()
    st = core.drone("a")
    assert core.run(st, Moment(seq=1, pose=(0.0, 0.0, 0.0), image=IMG), ConstBackend()) is None
    assert st.counters["no_map"] == 1
    core2 = _core(empty_map=EmptyMapSpec(shape=(50, 60), res=2.0))
    st2 = core2.drone("a")
    res = core2.run(st2, Moment(seq=1, pose=(100.0, 200.0, 0.3), image=IMG), ConstBackend(3.0))
    assert res is not None and res.tile is not None
    m = st2.map
    assert m.shape == (50, 60)
    # centred on the first pose
    assert m.origin == (100.0 - 60.0, 200.0 - 50.0)
    rows, cols, _, _ = window_sampled_cells(m.shape, m.origin, m.res, (100.0, 200.0), 0.3, SPEC)
    np.testing.assert_allclose(m.heights[rows, cols], 3.0)


def test_a_new_prior_replaces_the_map_the_same_prior_does_not():
    core = _core()
    assert core.set_map("a", _prior(5.0))
    st = core.drone("a")
    core.run(st, Moment(seq=1, pose=(40.0, 40.0, 0.0), image=IMG), ConstBackend(20.0))
    fused_version = st.map.version
    # the same prior again (a client re-sending after a restart): ignored, the fused map stays
    assert not core.set_map("a", _prior(5.0))
    assert st.map.version == fused_version and np.nanmax(st.map.heights) > 5.0
    assert st.counters["priors_ignored_same"] == 1
    # a different prior: replaces, version keeps increasing, carried offset reset
    st.fuser.offset[:] = 3.0
    assert core.set_map("a", _prior(7.0))
    assert st.map.version > fused_version
    assert np.nanmax(st.map.heights) == 7.0
    np.testing.assert_array_equal(st.fuser.offset, 0.0)


def test_a_prior_of_an_unsupported_resolution_is_refused_and_counted():
    """A 0.1 m prior (400 map cells per 2 m window cell) is refused, counted, and the map kept; a 1 m
    prior is taken and a moment writes every map cell under the 8 x 2 m window (256, not 64)."""
    core = _core()
    assert core.set_map("a", _prior(5.0))
    st = core.drone("a")
    fine = GridMap.from_prior(np.full((800, 800), 9.0, np.float32), (0.0, 0.0), 0.1)
    assert not core.set_map("a", fine)
    assert st.counters["priors"] == 2 and st.counters["priors_rejected"] == 1
    assert st.counters["priors_replaced"] == 0 and st.map.res == 2.0 and np.nanmax(st.map.heights) == 5.0
    assert "0.1" in core.last_error and "0.5-5 m" in core.last_error
    assert core.counters()["priors_rejected"] == 1
    # the service keeps running: a moment on the kept map, then a supported 1 m prior
    assert core.run(st, Moment(seq=1, pose=(40.0, 40.0, 0.0), image=IMG), ConstBackend(3.0)) is not None
    assert core.set_map("a", GridMap.from_prior(np.full((80, 80), 5.0, np.float32), (0.0, 0.0), 1.0))
    assert st.map.res == 1.0 and st.counters["priors_rejected"] == 1
    assert core.run(st, Moment(seq=2, pose=(40.0, 40.0, 0.0), image=IMG), ConstBackend(3.0)) is not None
    assert int(np.count_nonzero(st.map.count)) == (8 * 2) ** 2
    # a map factory's map of 0.1 m is refused the same way: no map
    core2 = _core(map_factory=lambda d, xy: GridMap.empty((100, 100), (0.0, 0.0), 0.1))
    st2 = core2.drone("b")
    assert core2.run(st2, Moment(seq=1, pose=(5.0, 5.0, 0.0), image=IMG), ConstBackend()) is None
    assert st2.counters["priors_rejected"] == 1 and st2.counters["no_map"] == 1


def test_step_errors_are_counted_and_leave_the_map():
    class Broken(ConstBackend):
        def _run(self, inputs):
            raise RuntimeError("engine died")

    core = _core()
    core.set_map("a", _prior())
    st = core.drone("a")
    before = st.map.copy()
    assert core.run(st, Moment(seq=1, pose=(40.0, 40.0, 0.0), image=IMG), Broken()) is None
    assert st.counters["step_errors"] == 1 and "engine died" in core.last_error
    np.testing.assert_array_equal(st.map.heights, before.heights)


def test_counters_sum_over_drones():
    core = _core()
    core.on_frame("a", 1, "f", 0.0)
    core.on_frame("b", 1, "f", 0.0)
    core.on_keypoints("b", 1, "k")
    c = core.counters()
    assert c["frames"] == 2 and c["keypoints"] == 1 and c["pairs"] == 1 and c["drones"] == 2


# --- region queries -------------------------------------------------------------------------------


def test_parse_region():
    m = GridMap.empty((40, 50), (100.0, 200.0), 2.0)
    assert parse_region({}, m) is None
    assert parse_region({"r0": "2", "c0": "3", "h": "4", "w": "5"}, m) == (2, 6, 3, 8)
    assert parse_region({"r0": "38", "c0": "-2", "h": "10", "w": "4"}, m) == (38, 40, 0, 2)  # clipped
    # world box: x 104..110 -> cols 2..5, y 200..203 -> rows 0..2
    assert parse_region({"x0": "104", "y0": "200", "x1": "110", "y1": "203"}, m) == (0, 2, 2, 5)


@pytest.mark.parametrize(
    "params, match",
    [
        ({"r0": "1"}, "missing"),
        ({"r0": "a", "c0": "0", "h": "1", "w": "1"}, "integers"),
        ({"r0": "0", "c0": "0", "h": "0", "w": "1"}, ">= 1"),
        ({"r0": "100", "c0": "0", "h": "1", "w": "1"}, "outside"),
        ({"x0": "0", "y0": "0", "x1": "1", "y1": "1"}, "overlap"),
        ({"x0": "5", "y0": "0", "x1": "1", "y1": "1"}, "bounds"),
        ({"r0": "0", "c0": "0", "h": "1", "w": "1", "x0": "1"}, "not both"),
        ({"zoom": "2"}, "unknown"),
    ],
)
def test_parse_region_errors(params, match):
    m = GridMap.empty((40, 50), (100.0, 200.0), 2.0)
    with pytest.raises(ValueError, match=match):
        parse_region(params, m)


def test_parse_query_params():
    assert parse_query_params("r0=1;c0=2&h=3") == {"r0": "1", "c0": "2", "h": "3"}
    assert parse_query_params("") == {}


def test_crop_moves_the_origin():
    m = GridMap.empty((40, 50), (100.0, 200.0), 2.0)
    m.heights[5, 7] = 9.0
    c = m.crop(5, 10, 7, 12)
    assert c.origin == (114.0, 210.0) and c.shape == (5, 5) and c.heights[0, 0] == 9.0


# --- the service config -------------------------------------------------------------------------


def test_every_fusion_param_is_a_mapper_option():
    argv = ["--fusion.kp-floor", "0", "--fusion.blend", "mean", "--no-fusion.carve", "--no-fusion.view-mask"]
    argv += ["--fusion.carve-sigma", "2.5", "--fusion.carve-cell-m", "1", "--fusion.weight-cap", "4"]
    argv += ["--fusion.prior-weight", "2", "--fusion.obs-weight", "0.5", "--cell", "1.5"]
    cfg = parse_config(MapperConfig, argv)
    core = build_core(cfg, ConstBackend(n=6, w=8))
    assert core.params == FusionParams(
        window=WindowSpec(size=8, cell=1.5),
        prior_weight=2.0,
        obs_weight=0.5,
        weight_cap=4.0,
        kp_floor=0.0,
        view_mask=False,
        carve=False,
        carve_sigma=2.5,
        carve_cell_m=1.0,
        blend="mean",
    )
    default = build_core(MapperConfig(), ConstBackend(n=6, w=8)).params
    assert default == FusionParams(window=WindowSpec(8, 2.0))


def test_mapper_config_refuses_a_bad_fusion_and_a_window_of_its_own():
    with pytest.raises(ValueError, match="blend"):
        MapperConfig(fusion=FusionParams(blend="max"))
    with pytest.raises(ValueError, match="--cell"):
        MapperConfig(fusion=FusionParams(window=WindowSpec(16, 2.0)))
    with pytest.raises(SystemExit):
        parse_config(MapperConfig, ["--fusion.blend", "max"])
