"""Mapper node on the in-memory FakeBus: keys, tiles, drones kept apart, priors, queries, status, saving."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.window import WindowSpec, window_sampled_cells
from proto import (
    Frame,
    HeightMap,
    HeightMapTile,
    Intrinsics,
    Keypoints,
    MapInfo,
    encode,
    encode_image,
    keys,
)
from services.mapper.core import MapperCore
from services.mapper.fusion import FusionParams
from services.mapper.node import MapperNode, frame_pose
from services.mapper.persist import MapStore
from services.runtime.testing import FakeBus
from tests.mapper.test_fusion import ConstBackend

SPEC = WindowSpec(size=8, cell=2.0)
PARAMS = FusionParams(
    window=SPEC, weight_cap=4.0, view_mask=False, blend="raise"
)  # the node tests below write whole windows, and a higher output is taken at once
INTR = Intrinsics(fx=100.0, fy=100.0, cx=32.0, cy=32.0)


def camera_pose(x: float, y: float, yaw: float, z: float = 30.0) -> np.ndarray:
    """Camera looking along ``yaw``, 30 degrees down."""
    pitch = np.deg2rad(30)
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], axis=1)
    T[:3, 3] = [x, y, z]
    return T


def stamp_of(seq: int) -> float:
    """The capture time the test frames and their keypoints share (pairing checks it)."""
    return 1000.0 + 0.1 * seq


def frame(
    drone: str, seq: int, x: float = 40.0, y: float = 40.0, yaw: float = 0.0, stamp: float | None = None
) -> Frame:
    img = np.full((64, 64, 3), seq % 255, np.uint8)
    return Frame(
        drone_id=drone,
        seq=seq,
        image=encode_image(img),
        intrinsics=INTR,
        world_T_camera=camera_pose(x, y, yaw),
        drone_pose=np.array([x, y, 30.0, yaw]),
        stamp=stamp_of(seq) if stamp is None else stamp,
    )


def kps(drone: str, seq: int, pts=None, stamp: float | None = None) -> Keypoints:
    pts = np.array([[44.0, 40.0, 6.0], [46.0, 38.0, 3.0]], np.float32) if pts is None else pts
    n = len(pts)
    return Keypoints(
        drone_id=drone,
        frame_seq=seq,
        points=pts,
        track_ids=np.arange(n),
        obs_counts=np.ones(n, np.int32),
        sigma=np.full(n, 0.1, np.float32),
        stamp=stamp_of(seq) if stamp is None else stamp,
    )


def prior_msg(drone: str, value: float = 5.0, shape=(40, 40), prior_id: int | None = None) -> HeightMap:
    h = np.full(shape, value, np.float32)
    h[:2] = np.nan
    return HeightMap(
        drone_id=drone,
        version=0,
        x0=0.0,
        y0=0.0,
        res=2.0,
        heights=h,
        confidence=np.where(np.isfinite(h), 1.0, 0.0).astype(np.float32),
        prior_id=prior_id,
    )


def make(value: float = 10.0, store=None, allowed=None):
    bus = FakeBus("mapper", "t")
    core = MapperCore(PARAMS, n_keypoints=6)
    backend = ConstBackend(value, n=6, w=SPEC.size)
    node = MapperNode(bus, core, backend, store=store, allowed=allowed, clock=lambda: 100.0)
    node.declare()
    return bus, core, node, backend


def test_frame_pose_prefers_the_drone_pose():
    f = frame("d1", 1, x=3.0, y=4.0, yaw=0.5)
    assert frame_pose(f) == pytest.approx((3.0, 4.0, 0.5))
    g = Frame(drone_id="d1", seq=1, image=f.image, intrinsics=INTR, world_T_camera=camera_pose(3.0, 4.0, 0.5))
    assert frame_pose(g) == pytest.approx((3.0, 4.0, 0.5))


def test_two_drones_get_their_own_tiles_and_maps():
    bus, core, node, backend = make()
    for d, v in (("d1", 5.0), ("d2", 7.0)):
        bus.inject(keys.prior_key(d), prior_msg(d, v))
    first = bus.messages(keys.update_key("d1"), HeightMapTile)
    assert len(first) == 1 and first[0].heights.shape == (40, 40)  # the whole new map
    d2_before = core.drones["d2"].map.copy()
    bus.clear()

    bus.inject(keys.frame_key("d1"), frame("d1", 1, stamp=99.99))
    bus.inject(keys.keypoints_key("d1"), kps("d1", 1, stamp=99.99))
    assert node.process_pending() == 1

    tiles = bus.messages(keys.update_key("d1"), HeightMapTile)
    assert len(tiles) == 1 and not bus.messages(keys.update_key("d2"))
    t = tiles[0]
    m = core.drones["d1"].map
    assert t.drone_id == "d1" and t.version == m.version == 1
    h, w = t.heights.shape
    np.testing.assert_array_equal(t.heights, m.heights[t.row0 : t.row0 + h, t.col0 : t.col0 + w])
    assert (t.grid_rows, t.grid_cols, t.res) == (40, 40, 2.0)
    rows, cols, _, _ = window_sampled_cells(m.shape, m.origin, m.res, (40.0, 40.0), 0.0, SPEC)
    np.testing.assert_allclose(m.heights[rows, cols], 10.0)  # blend "raise": a higher output at once
    # the keypoints reached the model in window coordinates
    kp_in = backend.seen[-1]["keypoints"][0]
    np.testing.assert_allclose(kp_in[0], [SPEC.size / 2, 2.0, 6.0], atol=1e-5)
    assert backend.seen[-1]["kp_valid"][0].sum() == 2
    # d2 untouched
    d2 = core.drones["d2"].map
    np.testing.assert_array_equal(d2.heights, d2_before.heights)
    assert d2.version == d2_before.version
    # frame-to-tile latency is a status metric
    assert bus.status().metrics["frame_to_tile_ms_p50"] == pytest.approx(10.0, abs=1e-3)


def test_invalid_drone_ids_are_rejected_and_counted():
    bus, core, node, _ = make()
    bus.inject("vgf/status/camera/frame", frame("d1", 1))  # reserved id in the key
    bus.inject("vgf/bad!id/slam/keypoints", kps("d1", 1))
    assert core.drones == {}
    assert bus.status().counters["rejected_drone_id"] == 2
    # a message whose drone id differs from its key is dropped by the runtime before the core
    bus.inject(keys.frame_key("d2"), frame("d1", 1))
    assert "d2" not in core.drones and "d1" not in core.drones
    assert bus.status().counters["decode_errors"] == 1


def test_allowed_drones_only():
    bus, core, node, _ = make(allowed={"d1"})
    bus.inject(keys.frame_key("d9"), frame("d9", 1))
    assert "d9" not in core.drones
    assert bus.status().counters["rejected_drone_id"] == 1


def test_frames_faster_than_inference_process_the_newest():
    bus, core, node, backend = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1"))
    for s in range(1, 6):
        bus.inject(keys.keypoints_key("d1"), kps("d1", s))  # keypoints first this time
        bus.inject(keys.frame_key("d1"), frame("d1", s))
    assert node.process_pending() == 1
    assert backend.seen[-1]["image"][0, 0, 0, 0] == pytest.approx(5 / 255)  # frame 5
    c = bus.status().counters
    assert c["processed"] == 1 and c["dropped_superseded"] == 4 and c["pairs"] == 5
    bus.inject(keys.frame_key("d1"), frame("d1", 3))  # late: older than the processed one
    assert bus.status().counters["dropped_stale"] == 1


def test_same_prior_again_keeps_the_fused_map():
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1"))
    bus.inject(keys.frame_key("d1"), frame("d1", 1))
    bus.inject(keys.keypoints_key("d1"), kps("d1", 1))
    node.process_pending()
    v = core.drones["d1"].map.version
    bus.clear()
    bus.inject(keys.prior_key("d1"), prior_msg("d1"))
    assert core.drones["d1"].map.version == v and not bus.messages(keys.update_key("d1"))
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 9.0))
    tiles = bus.messages(keys.update_key("d1"), HeightMapTile)
    assert len(tiles) == 1 and tiles[0].version > v and np.nanmax(tiles[0].heights) == 9.0


def test_height_queries_whole_region_world_and_wildcard():
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0))
    bus.inject(keys.prior_key("d2"), prior_msg("d2", 7.0, shape=(20, 30)))
    whole = bus.query(keys.height_key("d1"), HeightMap)
    assert len(whole) == 1
    m = core.drones["d1"].map
    np.testing.assert_array_equal(whole[0].heights, m.heights)
    assert whole[0].version == m.version and whole[0].drone_id == "d1"
    part = bus.query(keys.height_key("d1") + "?r0=4;c0=6;h=3;w=5", HeightMap)[0]
    assert part.heights.shape == (3, 5) and (part.x0, part.y0) == (12.0, 8.0)
    np.testing.assert_array_equal(part.heights, m.heights[4:7, 6:11])
    amp = bus.query(keys.height_key("d1") + "?r0=4&c0=6&h=3&w=5", HeightMap)[0]
    np.testing.assert_array_equal(amp.heights, part.heights)
    box = bus.query(keys.height_key("d1") + "?x0=10;y0=10;x1=20;y1=14", HeightMap)[0]
    assert box.heights.shape == (2, 5) and (box.x0, box.y0) == (10.0, 10.0)
    every = bus.query("vgf/*/map/height", HeightMap)
    assert sorted(h.drone_id for h in every) == ["d1", "d2"]
    with pytest.raises(ValueError, match="unknown query"):
        bus.query(keys.height_key("d1") + "?zoom=3", HeightMap)
    with pytest.raises(LookupError, match="no map"):
        bus.query(keys.height_key("d7"), HeightMap)


def test_bad_messages_do_not_stop_the_node():
    bus, core, node, _ = make()
    bus.inject(keys.frame_key("d1"), b"\x00garbage")
    bus.inject(keys.prior_key("d1"), encode(kps("d1", 1)))  # wrong type on the key
    assert bus.status().counters["decode_errors"] == 2
    bus.inject(keys.prior_key("d1"), prior_msg("d1"))
    bus.inject(keys.frame_key("d1"), frame("d1", 1))
    bus.inject(keys.keypoints_key("d1"), kps("d1", 1))
    assert node.process_pending() == 1


def test_save_and_restore(tmp_path):
    store = MapStore(tmp_path, PARAMS.weight_cap)
    bus, core, node, _ = make(store=store)
    for d in ("d1", "d2"):
        bus.inject(keys.prior_key(d), prior_msg(d))
        bus.inject(keys.frame_key(d), frame(d, 1, yaw=0.3))
        bus.inject(keys.keypoints_key(d), kps(d, 1))
    node.process_pending()
    assert node.save_all() == 2
    assert node.save_all() == 0  # nothing changed since
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == ["d1.npz", "d2.npz"]

    bus2, core2, node2, _ = make(store=store)
    assert node2.epoch > node.epoch  # (epoch, version) never goes back across restarts
    assert int((tmp_path / "epoch").read_text()) == node2.epoch
    assert node2.restore() == 2
    for d in ("d1", "d2"):
        a, b = core.drones[d].map, core2.drones[d].map
        np.testing.assert_array_equal(a.heights, b.heights)
        np.testing.assert_array_equal(a.weight, b.weight)
        np.testing.assert_array_equal(a.count, b.count)
        assert a.version == b.version and a.prior_digest == b.prior_digest
    # the client sends the same prior after the restart: the restored map is kept, and confirmed
    bus2.inject(keys.prior_key("d1"), prior_msg("d1"))
    assert core2.drones["d1"].map.version == core.drones["d1"].map.version
    (info,) = bus2.messages(keys.info_key("d1"), MapInfo)
    assert (info.state, info.epoch, info.version) == ("mapping", node2.epoch, core.drones["d1"].map.version)


def test_prior_ids_same_ignored_new_replaces_and_every_prior_is_confirmed():
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0, prior_id=7))
    bus.inject(keys.frame_key("d1"), frame("d1", 1))
    bus.inject(keys.keypoints_key("d1"), kps("d1", 1))
    node.process_pending()
    refined = core.drones["d1"].map.heights.copy()
    # the same id again (a client re-sending until confirmed), even with other content: ignored
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 9.0, prior_id=7))
    np.testing.assert_array_equal(core.drones["d1"].map.heights, refined)
    infos = bus.messages(keys.info_key("d1"), MapInfo)
    assert [i.prior_id for i in infos] == [7, 7] and all(i.state == "mapping" for i in infos)
    st = core.drones["d1"].counters
    assert (st["priors"], st["priors_ignored_same"], st["priors_replaced"]) == (2, 1, 0)
    # a new id replaces the map, counted
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 9.0, prior_id=8))
    assert np.nanmax(core.drones["d1"].map.heights) == 9.0 and st["priors_replaced"] == 1
    assert bus.messages(keys.info_key("d1"), MapInfo)[-1].prior_id == 8
    tile = bus.messages(keys.update_key("d1"), HeightMapTile)[-1]
    assert (tile.prior_id, tile.epoch, tile.frame_seq) == (8, node.epoch, None)


def test_an_all_nan_prior_is_refused_and_the_map_kept(caplog):
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0))
    before = core.drones["d1"].map.heights.copy()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", float("nan")))
    np.testing.assert_array_equal(core.drones["d1"].map.heights, before)
    assert bus.status().counters["priors_rejected"] == 1
    assert "no cell has a finite height" in caplog.text


def test_a_prior_of_an_unsupported_resolution_is_refused_unconfirmed_and_the_map_kept(caplog):
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0, prior_id=1))
    before = core.drones["d1"].map.heights.copy()
    infos = len(bus.messages(keys.info_key("d1"), MapInfo))
    fine = dataclasses.replace(prior_msg("d1", 9.0, prior_id=2), res=0.1)
    bus.inject(keys.prior_key("d1"), fine)
    np.testing.assert_array_equal(core.drones["d1"].map.heights, before)
    assert bus.status().counters["priors_rejected"] == 1
    assert len(bus.messages(keys.info_key("d1"), MapInfo)) == infos  # not confirmed: the client re-sends
    assert "0.5-5 m" in caplog.text and "ignored (the current map" not in caplog.text


def test_every_moment_answers_with_a_tile_carrying_its_frame():
    bus, core, node, _ = make(value=5.0)  # the model returns the prior's height: nothing changes
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0))
    bus.clear()
    for seq in (1, 2):
        bus.inject(keys.frame_key("d1"), frame("d1", seq))
        bus.inject(keys.keypoints_key("d1"), kps("d1", seq, pts=np.zeros((0, 3), np.float32)))
        node.process_pending()
    tiles = bus.messages(keys.update_key("d1"), HeightMapTile)
    assert [(t.frame_seq, t.frame_stamp) for t in tiles] == [(1, stamp_of(1)), (2, stamp_of(2))]
    assert all(t.epoch == node.epoch for t in tiles)


def test_frames_without_map_are_said_once_and_ask_for_a_prior(caplog):
    bus, core, node, _ = make()
    for seq in (1, 2, 3):
        bus.inject(keys.frame_key("d1"), frame("d1", seq))
        bus.inject(keys.keypoints_key("d1"), kps("d1", seq))
        node.process_pending()
    assert caplog.text.count("has no map") == 1
    infos = bus.messages(keys.info_key("d1"), MapInfo)
    assert len(infos) == 1 and infos[0].state == "no-map"
    assert bus.status().counters["no_map"] == 3


def test_a_restarted_drone_opens_a_new_epoch_and_keeps_mapping():
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0))
    for seq in (1, 2, 1_000_000, 3, 4):
        bus.inject(keys.frame_key("d1"), frame("d1", seq))
        bus.inject(keys.keypoints_key("d1"), kps("d1", seq))
        node.process_pending()
    c = bus.status().counters
    assert c["processed"] == 5 and c["epochs"] == 2 and c.get("dropped_stale", 0) == 0


def test_keypoints_from_another_time_are_not_used():
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0))
    bus.inject(keys.frame_key("d1"), frame("d1", 1))
    bus.inject(keys.keypoints_key("d1"), kps("d1", 1, stamp=stamp_of(1) - 60.0))
    assert node.process_pending() == 0
    assert bus.status().counters["keypoints_mismatched"] == 1


def test_status_queries_do_not_reach_the_map_queryable():
    bus, core, node, _ = make()
    bus.inject(keys.prior_key("d1"), prior_msg("d1", 5.0))
    assert node.on_height_query("vgf/status/**", {}) is None
    assert node.on_info_query("vgf/status/**", {}) is None
    assert [k for k, _ in node.on_height_query("vgf/*/map/height", {})] == ["vgf/d1/map/height"]


def test_worker_thread_processes_and_stop_saves(tmp_path):
    import threading

    store = MapStore(tmp_path, PARAMS.weight_cap)
    bus, core, node, _ = make(store=store)
    done = threading.Event()
    orig = node._process

    def spy(*a):
        orig(*a)
        done.set()

    node._process = spy
    node.start()
    try:
        bus.inject(keys.prior_key("d1"), prior_msg("d1"))
        bus.inject(keys.frame_key("d1"), frame("d1", 1))
        bus.inject(keys.keypoints_key("d1"), kps("d1", 1))
        assert done.wait(10.0)
    finally:
        node.stop()
    assert (tmp_path / "d1.npz").is_file()
    assert bus.status().counters["processed"] == 1


# --- config and CLI ---------------------------------------------------------------------------------


def test_config_prior_entries_and_validation():
    from services.mapper.config import MapperConfig

    cfg = MapperConfig(prior=["maps/all.npz", "d1=maps/d1.tif", "/abs/a=b.npz"])
    files = cfg.prior_files()
    assert str(files["d1"]) == "maps/d1.tif" and str(files["*"]) == "/abs/a=b.npz"
    for bad in ({"threads": 0}, {"prior": ["=x"]}, {"empty_origin": [1.0]}, {"save_interval_s": 0.0}):
        with pytest.raises(ValueError):
            MapperConfig(**bad)


def test_build_core_checks_the_model_facts():
    from services.mapper.__main__ import build_core
    from services.mapper.config import MapperConfig

    backend = ConstBackend(n=6, w=8)
    core = build_core(
        MapperConfig(empty_rows=30, empty_origin=[0.0, 0.0], fusion=FusionParams(weight_cap=3.0)), backend
    )
    assert core.params.window.size == 8 and core.n_keypoints == 6 and core.params.weight_cap == 3.0
    assert core.empty_map.shape == (30, 30) and core.empty_map.origin == (0.0, 0.0)
    with pytest.raises(ValueError, match="window"):
        build_core(MapperConfig(window=20), backend)
    with pytest.raises(ValueError, match="n-keypoints"):
        build_core(MapperConfig(n_keypoints=50), backend)


def test_main_without_a_model_exits_2(tmp_path, capsys):
    from services.mapper.__main__ import main

    assert main(["--backend", "ort", "--model", str(tmp_path / "none.onnx")]) == 2
    assert "not found" in capsys.readouterr().err


def test_the_frames_camera_reaches_the_carving():
    from services.mapper.node import moment_of

    f = frame("d1", 1, x=12.0, y=40.0)
    mo = moment_of(f, kps("d1", 1))
    assert mo.view is not None and (mo.view.width, mo.view.height) == (64, 64)
    np.testing.assert_allclose(mo.view.centre, [12.0, 40.0, 30.0])
    assert mo.view.intrinsics == (INTR.fx, INTR.fy, INTR.cx, INTR.cy)
    # a model that says 20 m everywhere, ground keypoints 30 m ahead on a fan of rays from 30 m up
    pts = np.array([[42.0, y, 0.0] for y in np.arange(24.0, 56.5, 0.5)], np.float32)
    maps = {}
    for carve in (True, False):
        bus = FakeBus("mapper", "t")
        core = MapperCore(FusionParams(window=SPEC, carve=carve, blend="raise"), n_keypoints=6)
        node = MapperNode(bus, core, ConstBackend(20.0, n=6, w=SPEC.size), clock=lambda: 100.0)
        node.declare()
        bus.inject(keys.prior_key("d1"), prior_msg("d1", 0.0))
        bus.inject(keys.frame_key("d1"), f)
        bus.inject(keys.keypoints_key("d1"), kps("d1", 1, pts))
        assert node.process_pending() == 1
        maps[carve] = core.drones["d1"].map.heights.copy()
        tile = bus.messages(keys.update_key("d1"), HeightMapTile)[-1]
        h, w = tile.heights.shape
        np.testing.assert_array_equal(
            tile.heights, maps[carve][tile.row0 : tile.row0 + h, tile.col0 : tile.col0 + w]
        )
    lowered = maps[True] < maps[False]
    assert lowered.sum() >= 5 and np.all(maps[True][lowered] < 20.0)


def test_an_evicted_drone_gets_its_saved_map_back(tmp_path):
    store = MapStore(tmp_path, PARAMS.weight_cap)
    bus = FakeBus("mapper", "t")
    core = MapperCore(PARAMS, n_keypoints=6, max_drones=1)
    node = MapperNode(bus, core, ConstBackend(10.0), store)
    node.declare()
    bus.inject(keys.prior_key("a"), prior_msg("a", 5.0, prior_id=3))
    bus.inject(keys.frame_key("a"), frame("a", 1))
    bus.inject(keys.keypoints_key("a"), kps("a", 1))
    node.process_pending()
    refined = core.drones["a"].map.heights.copy()
    assert core.drones["a"].dirty  # not saved yet: the eviction saves it
    bus.inject(keys.prior_key("b"), prior_msg("b", 5.0))  # "a" is evicted to serve "b"
    assert "a" not in core.drones and bus.status().counters["drones_evicted"] == 1
    bus.inject(keys.prior_key("a"), prior_msg("a", 5.0, prior_id=3))  # "a" comes back, same prior
    np.testing.assert_array_equal(core.drones["a"].map.heights, refined)


def test_the_priors_crs_stays_with_the_map_on_tiles_replies_info_and_saves(tmp_path):
    store = MapStore(tmp_path, PARAMS.weight_cap)
    bus, core, node, _ = make(store=store)
    bus.inject(keys.prior_key("d1"), prior_msg("d1", prior_id=3).replace(crs="EPSG:32633"))
    bus.inject(keys.prior_key("d2"), prior_msg("d2", prior_id=4))  # no CRS: none anywhere
    bus.inject(keys.frame_key("d1"), frame("d1", 1))
    bus.inject(keys.keypoints_key("d1"), kps("d1", 1))
    assert node.process_pending() == 1
    tiles = bus.messages(keys.update_key("d1"), HeightMapTile)
    assert len(tiles) == 2 and tiles[1].frame_seq == 1  # the prior's full tile, then the moment's
    assert [t.crs for t in tiles] == ["EPSG:32633"] * 2
    assert [i.crs for i in bus.messages(keys.info_key("d1"), MapInfo)] == ["EPSG:32633"]
    assert bus.query(keys.height_key("d1"), HeightMap)[0].crs == "EPSG:32633"
    assert bus.query(keys.height_key("d1") + "?r0=4;c0=6;h=3;w=5", HeightMap)[0].crs == "EPSG:32633"
    assert node.map_info("d1").crs == "EPSG:32633"
    assert bus.messages(keys.update_key("d2"), HeightMapTile)[0].crs is None
    assert bus.query(keys.height_key("d2"), HeightMap)[0].crs is None and node.map_info("d2").crs is None
    assert node.save_all() == 2

    bus2, core2, node2, _ = make(store=store)  # a restarted mapper: the saved map keeps its CRS
    assert node2.restore() == 2
    assert bus2.query(keys.height_key("d1"), HeightMap)[0].crs == "EPSG:32633"
    assert node2.map_info("d2").crs is None
    bus2.inject(keys.prior_key("d1"), prior_msg("d1", 7.0, prior_id=5).replace(crs="EPSG:32634"))
    assert bus2.messages(keys.update_key("d1"), HeightMapTile)[0].crs == "EPSG:32634"  # a new prior's
