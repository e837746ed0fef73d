"""Mapper instances sharing a fleet (--fleet.shard) on the FakeBus: a drone's map handed over with its
(epoch, version), the old owner releasing it, a pending moment of a released drone never run."""

from __future__ import annotations

import numpy as np

from proto import HeightMap, HeightMapTile, MapInfo, keys
from services.mapper.core import MapperCore
from services.mapper.node import MapperNode
from services.runtime.config import FleetConfig
from services.runtime.ownership import rendezvous_owner
from services.runtime.testing import FakeBus
from tests.mapper.test_fusion import ConstBackend
from tests.mapper.test_node import PARAMS, SPEC, frame, kps, prior_msg


def make(instance: str, value: float, epoch: int, store=None) -> tuple[FakeBus, MapperNode]:
    bus = FakeBus("mapper", instance)
    core = MapperCore(PARAMS, n_keypoints=6)
    node = MapperNode(
        bus, core, ConstBackend(value, n=6, w=SPEC.size), store=store, clock=lambda: 100.0, epoch=epoch,
        fleet=FleetConfig(shard=True),
    )  # fmt: skip
    node.declare()
    return bus, node


def moment(bus: FakeBus, node: MapperNode, d: str, seq: int) -> list[HeightMapTile]:
    bus.clear()
    bus.inject(keys.frame_key(d), frame(d, seq))
    bus.inject(keys.keypoints_key(d), kps(d, seq))
    node.process_pending()
    return bus.messages(keys.update_key(d), HeightMapTile)


def test_a_drone_moves_with_its_map_and_its_version_continues():
    b0, n0 = make("m0", 10.0, epoch=2000)  # the old owner started later: its epoch is the larger
    b1, n1 = make("m1", 12.0, epoch=1000)
    b1.query = b0.query  # type: ignore[method-assign]  # one network: m1's takeover query reaches m0
    d = next(x for x in (f"d{i}" for i in range(200)) if rendezvous_owner(x, {"m0", "m1"}) == "m1")
    b0.inject(keys.prior_key(d), prior_msg(d, prior_id=3))
    t = [x for s in range(1, 4) for x in moment(b0, n0, d, s)]
    assert [x.version for x in t] == [1, 2, 3] and {x.epoch for x in t} == {2000}
    held = n0.core.drones[d].map.heights.copy()
    # a pair waits in m0's cache when m1 joins
    b0.inject(keys.frame_key(d), frame(d, 4))
    b0.inject(keys.keypoints_key(d), kps(d, 4))
    for b in (b0, b1):
        b.set_instances("mapper", {"m0", "m1"})
    assert n0.served() == {} and d in n0.core.drones  # held until its new owner asks
    got = moment(b1, n1, d, 5)  # m1's first frame of d: the takeover, then the moment
    assert d not in n0.core.drones and b0.status().counters["handoffs_out"] == 1
    assert b1.status().counters["handoffs_in"] == 1
    assert len(got) == 1 and (got[0].epoch, got[0].version) == (2000, 4)  # continues m0's (2000, 3)
    m = n1.core.drones[d].map
    assert m.prior_digest == "id:3"  # the client's prior sent again is the same: ignored
    untouched = ~np.isclose(m.heights, 12.0) & np.isfinite(held)
    np.testing.assert_array_equal(m.heights[untouched], held[untouched])  # m0's map, carried over
    b0.clear()
    assert n0.process_pending() == 0  # m0's waiting pair went with the drone: nothing runs there
    assert not b0.messages(keys.update_key(d), HeightMapTile)
    b0.inject(keys.frame_key(d), frame(d, 6))
    assert b0.status().counters["not_owned"] >= 1 and d not in n0.core.drones
    assert b1.status().drones == {d: 4} and b0.status().drones == {}


def test_a_saved_map_taken_over_from_the_store_continues_above_its_epoch(tmp_path):
    from services.mapper.persist import MapStore

    store = MapStore(tmp_path, PARAMS.weight_cap)
    b0, n0 = make("m0", 10.0, epoch=5000, store=store)
    d = "d1"
    b0.inject(keys.prior_key(d), prior_msg(d, prior_id=1))
    last = moment(b0, n0, d, 1)[-1]
    n0.save_all()  # then m0 dies
    b1, n1 = make("m1", 12.0, epoch=1000, store=MapStore(tmp_path, PARAMS.weight_cap))
    got = moment(b1, n1, d, 2)
    assert b1.status().counters["takeovers_without_state"] == 1
    assert (got[0].epoch, got[0].version) > (last.epoch, last.version)
    assert got[0].epoch == 5001


def test_every_frame_a_drone_sends_is_accounted_for_through_a_handover():
    b0, n0 = make("m0", 10.0, epoch=2000)
    d = "d1"
    b0.inject(keys.prior_key(d), prior_msg(d, prior_id=3))
    for s in (1, 2, 5):  # seqs 3 and 4 never arrive
        moment(b0, n0, d, s)
    b0.inject(keys.frame_key(d), frame(d, 6))  # waits for its keypoints when the drone is handed over
    before = b0.status().counters
    assert before["frames_missing"] == 2 and before["processed"] == 3
    n0.on_height_query(keys.height_key(d), {"handoff": "m1"})
    n0._sync_counters()
    after = b0.status().counters
    assert after["processed"] == 3  # the drone's counters stay in the sums after it left
    assert after["frames_unpaired_dropped"] == 1  # seq 6, dropped with the drone
    assert after["frames"] == 4 == after["processed"] + after["frames_unpaired_dropped"]


def test_subscribe_owned_takes_only_the_owned_drones_frames_and_follows_the_view():
    bus = FakeBus("mapper", "m0")
    core = MapperCore(PARAMS, n_keypoints=6)
    node = MapperNode(
        bus, core, ConstBackend(10.0, n=6, w=SPEC.size), clock=lambda: 100.0,
        fleet=FleetConfig(shard=True, subscribe="owned"),
    )  # fmt: skip
    node.declare()
    bus.set_instances("mapper", {"m0", "m1"})
    mine = next(x for x in (f"d{i}" for i in range(200)) if rendezvous_owner(x, {"m0", "m1"}) == "m0")
    theirs = next(x for x in (f"d{i}" for i in range(200)) if rendezvous_owner(x, {"m0", "m1"}) == "m1")
    (frames,) = [s for s in bus.subscriptions if s.key == keys.any_drone("frame")]
    assert bus.sub_keys[id(frames)] == set()  # no drone heard of yet: no frame subscribed
    for d in (mine, theirs):
        bus.inject(keys.prior_key(d), prior_msg(d, prior_id=1))  # every prior arrives: drones learnt
    assert bus.sub_keys[id(frames)] == {keys.frame_key(mine)}
    assert set(node.served()) == {mine} and bus.status().counters["not_owned"] == 1  # their prior
    got = moment(bus, node, mine, 1)
    assert len(got) == 1
    assert moment(bus, node, theirs, 1) == [] and theirs not in core.drones  # never subscribed
    bus.set_instances("mapper", {"m0"})  # m1 gone: its drone is subscribed here now
    assert bus.sub_keys[id(frames)] == {keys.frame_key(mine), keys.frame_key(theirs)}
    assert moment(bus, node, theirs, 2) == []  # no map yet: m1 held it (here no handoff reply) ...
    assert bus.messages(keys.info_key(theirs))[-1].state == "no-map"  # ... so the client is asked
    bus.inject(keys.prior_key(theirs), prior_msg(theirs, prior_id=1))  # the client's re-send
    assert len(moment(bus, node, theirs, 3)) == 1
    bus.set_instances("mapper", {"m0", "m1"})  # m1 back: its drone goes again
    assert bus.sub_keys[id(frames)] == {keys.frame_key(mine)}


def test_only_the_owner_answers_map_queries():
    b0, n0 = make("m0", 10.0, epoch=1)
    b0.set_instances("mapper", {"m0", "m1"})
    theirs = next(x for x in (f"d{i}" for i in range(200)) if rendezvous_owner(x, {"m0", "m1"}) == "m1")
    mine = next(x for x in (f"d{i}" for i in range(200)) if rendezvous_owner(x, {"m0", "m1"}) == "m0")
    b0.inject(keys.prior_key(mine), prior_msg(mine, prior_id=1))
    assert [m.drone_id for m in b0.query(keys.any_drone("info"), MapInfo)] == [mine]
    assert [m.drone_id for m in b0.query(keys.any_drone("height"), HeightMap)] == [mine]
    for q in (keys.info_key(theirs), keys.height_key(theirs)):
        try:
            b0.query(q)
        except LookupError:
            continue
        raise AssertionError(f"{q} answered by a non-owner")
