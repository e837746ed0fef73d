"""Saved maps: round trip, atomic replace, bad files skipped; prior files."""

from __future__ import annotations

import os

import numpy as np
import pytest

import services.mapper.persist as persist
from common.geotiff import write_geotiff
from services.mapper.gridmap import GridMap, heights_digest
from services.mapper.persist import MapStore, load_map, load_prior_file, save_map


def _map() -> GridMap:
    rng = np.random.default_rng(0)
    h = rng.uniform(0, 50, (12, 17)).astype(np.float32)
    h[3, :] = np.nan
    m = GridMap.from_prior(h, (-10.0, 25.0), 2.0)
    m.weight[:] = rng.uniform(0, 4, m.shape)
    m.count[:] = rng.integers(0, 9, m.shape)
    m.version = 42
    return m


def test_round_trip_keeps_everything(tmp_path):
    m = _map()
    save_map(tmp_path / "d1.npz", m, "d1", weight_cap=4.0)
    drone, back = load_map(tmp_path / "d1.npz")
    assert drone == "d1"
    np.testing.assert_array_equal(back.heights, m.heights)
    np.testing.assert_array_equal(back.weight, m.weight)
    np.testing.assert_array_equal(back.count, m.count)
    assert (back.origin, back.res, back.version, back.prior_digest) == (m.origin, m.res, 42, m.prior_digest)
    with np.load(tmp_path / "d1.npz") as z:  # readable by anyone with numpy
        np.testing.assert_allclose(z["confidence"], np.clip(m.weight / 4.0, 0, 1))


def test_a_failed_write_leaves_the_previous_save(tmp_path, monkeypatch):
    m = _map()
    target = tmp_path / "d1.npz"
    save_map(target, m, "d1")
    m2 = m.copy()
    m2.version = 43

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(persist.os, "replace", broken)
    with pytest.raises(OSError, match="disk full"):
        save_map(target, m2, "d1")
    assert load_map(target)[1].version == 42
    assert os.listdir(tmp_path) == ["d1.npz"]  # the temporary file is gone


def test_store_skips_bad_files(tmp_path):
    store = MapStore(tmp_path / "state")
    store.save("d1", _map())
    (store.folder / "junk.npz").write_bytes(b"not a zip")
    save_map(store.folder / "d2.npz", _map(), "d3")  # holds another drone
    (store.folder / ".d1.npz.123.tmp").write_bytes(b"torn")  # a temp file left by a crash
    maps, problems = store.load_all()
    assert list(maps) == ["d1"]
    assert len(problems) == 2 and any("junk" in p for p in problems) and any("d3" in p for p in problems)
    with pytest.raises(ValueError, match="file"):
        store.path_for("../x")


def test_load_prior_file_npz(tmp_path):
    h = np.full((5, 6), 3.0, np.float32)
    h[0, 0] = np.nan
    np.savez(tmp_path / "p.npz", heights=h, origin=np.array([1.0, 2.0]), res=np.float64(2.0))
    m = load_prior_file(tmp_path / "p.npz", prior_weight=2.0)
    assert m.origin == (1.0, 2.0) and m.res == 2.0 and m.weight[1, 1] == 2.0 and m.weight[0, 0] == 0
    np.savez(tmp_path / "q.npz", heights=h, x0=1.0, y0=2.0, res=2.0, confidence=np.full(h.shape, 0.5))
    assert load_prior_file(tmp_path / "q.npz").weight[1, 1] == pytest.approx(0.5)
    np.savez(tmp_path / "bad.npz", heights=h)
    with pytest.raises(ValueError, match="origin"):
        load_prior_file(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError):
        load_prior_file(tmp_path / "none.npz")


def test_a_geotiff_prior_is_read_with_its_georeference(tmp_path):
    import tifffile

    h = np.arange(12, dtype=np.float32).reshape(3, 4)
    path = tmp_path / "prior.tif"
    tags = [
        (33550, "d", 3, (2.0, 2.0, 0.0), False),
        (33922, "d", 6, (0.0, 0.0, 0.0, 100.0, 200.0, 0.0), False),
    ]
    tifffile.imwrite(path, h, extratags=tags)
    g = load_prior_file(path)
    assert g.res == 2.0 and g.origin == (100.0, 200.0 - 6.0)
    np.testing.assert_array_equal(g.heights, h[::-1])  # rows grow north


# --- a bounded store, and a full mapper that still takes new drones -------------------------------


def _fill(store: MapStore, n: int, prefix: str = "d") -> list[str]:
    """Save ``n`` maps with strictly increasing modification times; returns the drone ids, oldest first."""
    ids = [f"{prefix}{i:03d}" for i in range(n)]
    t0 = 1_700_000_000
    for i, d in enumerate(ids):
        p = store.save(d, _map())
        os.utime(p, (t0 + i, t0 + i))
    return ids


def test_store_keeps_at_most_max_maps_deleting_the_oldest(tmp_path, caplog):
    store = MapStore(tmp_path, max_maps=3)
    ids = _fill(store, 3)
    assert store.evicted == 0
    with caplog.at_level("WARNING", logger=persist.log.name):
        store.save("new", _map())
    assert sorted(p.stem for p in store.saved_files()) == ["d001", "d002", "new"]
    assert store.evicted == 1 and ids[0] in caplog.text and "oldest" in caplog.text
    store.save("d001", _map())  # saving an existing drone replaces its file: nothing to delete
    assert store.evicted == 1 and len(store.saved_files()) == 3
    assert store.saved_files()[-1].stem == "d001"  # now the newest
    with pytest.raises(ValueError, match="max_maps"):
        MapStore(tmp_path, max_maps=0)


def test_load_all_reads_only_the_newest_max_maps_oldest_first(tmp_path):
    ids = _fill(MapStore(tmp_path, max_maps=100), 70)
    store = MapStore(tmp_path, max_maps=64)
    maps, problems = store.load_all()
    assert problems == [] and list(maps) == ids[6:]  # the 64 newest, oldest first
    assert len(list(tmp_path.glob("*.npz"))) == 70  # loading deletes nothing
    store.save("another", _map())
    assert len(store.saved_files()) == 64 and store.evicted == 7  # the 6 not loaded + the oldest loaded


def test_a_mapper_full_of_restored_maps_still_takes_a_new_drone(tmp_path, caplog):
    """65 saved maps, max_drones 64: restored like the node does, then a new drone gets a map."""
    from common.window import WindowSpec
    from services.mapper.core import EmptyMapSpec, MapperCore
    from services.mapper.fusion import FusionParams

    ids = _fill(MapStore(tmp_path, max_maps=100), 65)
    store = MapStore(tmp_path, max_maps=64)
    core = MapperCore(
        FusionParams(window=WindowSpec(size=8, cell=2.0)),
        n_keypoints=6,
        max_drones=64,
        empty_map=EmptyMapSpec((16, 16), 2.0),
    )
    maps, _ = store.load_all()
    for drone, gmap in maps.items():
        assert core.set_map(drone, gmap, is_prior=False)
        core.drones[drone].dirty = False
    assert len(core.drones) == 64 and core.service_counters["drones_evicted"] == 0
    before = {d: st.map.copy() for d, st in core.drones.items()}
    with caplog.at_level("WARNING", logger="vgf.mapper"):
        st = core.drone("newcomer")
    assert st is not None and core.ensure_map(st, (10.0, 10.0, 0.0)) and st.map is not None
    assert core.service_counters["drones_evicted"] == 1 and core.service_counters["rejected_drone_id"] == 0
    assert ids[1] not in core.drones  # the least recently active: the oldest restored
    assert f"drone {ids[1]} evicted" in caplog.text and "newcomer" in caplog.text
    for d, st in core.drones.items():  # every other drone's map is untouched
        if d != "newcomer":
            np.testing.assert_array_equal(st.map.heights, before[d].heights)
            assert st.map.version == before[d].version


def test_eviction_spares_busy_and_dirty_drones(tmp_path):
    import threading

    from common.window import WindowSpec
    from services.mapper.core import MapperCore
    from services.mapper.fusion import FusionParams

    core = MapperCore(FusionParams(window=WindowSpec(size=8, cell=2.0)), n_keypoints=6, max_drones=3)
    for d in ("a", "b", "c"):  # a is the least recently active
        core.set_map(d, _map())
    core.drones["c"].dirty = False  # saved: preferred over the dirty a and b
    assert core.drone("x") is not None and set(core.drones) == {"a", "b", "x"}
    assert core.drone("y") is not None and set(core.drones) == {"a", "b", "y"}  # x had no map: lost nothing
    core.set_map("y", _map())
    core.on_frame("a", 1, "fa", 0.0)
    core.on_keypoints("a", 1, "ka")  # a has a complete pair waiting: busy
    assert core.drone("z") is not None and set(core.drones) == {"a", "y", "z"}  # b: dirty, idle, oldest
    held, release = threading.Event(), threading.Event()

    def hold() -> None:  # another thread runs a moment on y and z (holds their map locks)
        with core.drones["y"].lock, core.drones["z"].lock:
            held.set()
            release.wait(5)

    t = threading.Thread(target=hold)
    t.start()
    try:
        assert held.wait(5)
        assert core.drone("w") is None  # every drone busy: refused, counted
        assert core.service_counters["rejected_drone_id"] == 1
    finally:
        release.set()
        t.join(5)
    assert core.drone("w") is not None and core.service_counters["drones_evicted"] == 4


# --- the map's CRS ---------------------------------------------------------------------------------


def test_the_crs_is_saved_and_an_old_save_without_it_loads(tmp_path):
    m = GridMap.from_prior(np.ones((4, 5), np.float32), (500000.0, 5500000.0), 2.0, crs="EPSG:32633")
    save_map(tmp_path / "d1.npz", m, "d1")
    _, back = load_map(tmp_path / "d1.npz")
    assert back.crs == "EPSG:32633" and back.prior_digest == m.prior_digest
    assert back.copy().crs == "EPSG:32633" and back.crop(0, 2, 1, 3).crs == "EPSG:32633"
    with np.load(tmp_path / "d1.npz") as z:  # a save written before the CRS existed: no "crs" key
        old = {k: z[k] for k in z.files if k != "crs"}
    np.savez(tmp_path / "d2.npz", **old)
    drone, legacy = load_map(tmp_path / "d2.npz")
    assert drone == "d1" and legacy.crs == ""
    np.testing.assert_array_equal(legacy.heights, m.heights)


def test_the_crs_is_part_of_the_prior_digest_only_when_given():
    h = np.ones((4, 5), np.float32)
    plain = GridMap.from_prior(h, (0.0, 0.0), 2.0)
    assert plain.crs == "" and plain.prior_digest == heights_digest(h, (0.0, 0.0), 2.0)  # as before
    utm33 = GridMap.from_prior(h, (0.0, 0.0), 2.0, crs="EPSG:32633")
    utm34 = GridMap.from_prior(h, (0.0, 0.0), 2.0, crs="EPSG:32634")
    assert len({plain.prior_digest, utm33.prior_digest, utm34.prior_digest}) == 3


def test_prior_files_carry_their_crs(tmp_path):
    h = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_geotiff(tmp_path / "p.tif", h, (500000.0, 5500000.0), 2.0, crs="EPSG:32633")
    g = load_prior_file(tmp_path / "p.tif")
    assert g.crs == "EPSG:32633" and g.origin == (500000.0, 5500000.0)
    np.testing.assert_array_equal(g.heights, h)
    np.savez(tmp_path / "p.npz", heights=h, origin=[1.0, 2.0], res=2.0, crs="EPSG:25832")
    assert load_prior_file(tmp_path / "p.npz").crs == "EPSG:25832"
    np.savez(tmp_path / "q.npz", heights=h, origin=[1.0, 2.0], res=2.0)
    assert load_prior_file(tmp_path / "q.npz").crs == ""
