"""The per-drone dispatcher: which state gets which message, what is refused, and the counts."""

from __future__ import annotations

from collections import Counter

import pytest

from proto import Pose, ProtoError, keys
from services.runtime.drones import EVICTED, REJECTED, Drones, check_message_drone
from services.runtime.testing import FakeBus


def pose(drone: str, seq: int) -> Pose:
    return Pose(drone_id=drone, seq=seq, x=float(seq), y=0.0, z=10.0, yaw=0.0)


class Track:
    """A toy per-drone state: the seqs it was handed."""

    def __init__(self, drone: str) -> None:
        self.drone = drone
        self.seqs: list[int] = []


def registry(create=Track, **kw) -> tuple[Drones[Track], Counter[str]]:  # type: ignore[no-untyped-def]
    counts: Counter[str] = Counter()
    drones: Drones[Track] = Drones(create, count=lambda name, n: counts.update({name: n}), **kw)
    return drones, counts


def test_each_drone_gets_its_own_state_created_once() -> None:
    drones, counts = registry()
    created: list[str] = []

    def on_pose(drone: str, st: Track, msg: Pose) -> None:
        if not st.seqs:
            created.append(drone)
        st.seqs.append(msg.seq)

    handler = drones.route(on_pose)
    for drone, seq in [("a1", 1), ("b2", 1), ("a1", 2), ("a1", 3), ("b2", 2)]:
        handler(pose(drone, seq), keys.pose_key(drone))
    assert created == ["a1", "b2"]
    assert {d: st.seqs for d, st in drones.items()} == {"a1": [1, 2, 3], "b2": [1, 2]}
    assert drones.get("a1") is drones.get("a1") and len(drones) == 2 and "a1" in drones
    assert counts[REJECTED] == 0


def test_bad_and_unserved_drone_ids_are_refused_and_counted() -> None:
    drones, counts = registry(allowed={"d1", "d2"})
    handed: list[str] = []
    handler = drones.route(lambda d, st, msg: handed.append(d))
    for key in [
        "vgf/status/pose",  # reserved id
        "vgf/bad!id/pose",  # not an id
        "vgf/d1/no/such/stream",  # not a stream
        "other/d1/pose",  # not a vgf key
        "vgf/d9/pose",  # valid, not served
        "vgf/d1/pose",
        "vgf/d2/pose",
    ]:
        handler(pose("d1", 1), key)
    assert handed == ["d1", "d2"]
    assert counts[REJECTED] == 5 and list(drones) == ["d1", "d2"]


def test_only_serves_one_drone() -> None:
    drones, counts = registry(only="d1")
    assert drones.drone_of(keys.frame_key("d1")) == "d1"
    assert drones.drone_of(keys.frame_key("d2")) is None
    assert counts[REJECTED] == 1
    with pytest.raises(ProtoError):
        Drones(Track, only="bad id")


def test_a_creator_that_refuses_and_a_creator_that_stores() -> None:
    store: dict[str, Track] = {}
    asked: list[str] = []

    def create(drone: str) -> Track | None:
        asked.append(drone)
        return None if drone == "full" else store.setdefault(drone, Track(drone))

    drones, counts = registry(create, keep=False)  # the owner stores: asked on every message
    assert drones.for_key("vgf/d1/pose") == ("d1", store["d1"])
    assert drones.for_key("vgf/d1/pose") == ("d1", store["d1"])
    assert drones.for_key("vgf/full/pose") is None
    assert asked == ["d1", "d1", "full"] and len(drones) == 0
    assert counts[REJECTED] == 0  # the creator counts its own refusals


def test_max_drones_evicts_the_oldest_or_refuses() -> None:
    evicted: list[tuple[str, list[int]]] = []
    drones, counts = registry(max_drones=2, on_evict=lambda d, st: evicted.append((d, st.seqs)))
    for d in ("a", "b"):
        drones.get(d).seqs.append(1)  # type: ignore[union-attr]
    assert drones.get("c") is not None
    assert list(drones) == ["b", "c"] and evicted == [("a", [1])] and counts[EVICTED] == 1
    busy, counts2 = registry(max_drones=1, evict=lambda states: None)
    assert busy.get("a") is not None and busy.get("b") is None
    assert list(busy) == ["a"] and counts2[REJECTED] == 1 and counts2[EVICTED] == 0


def test_message_drone_must_match_the_key() -> None:
    check_message_drone("vgf/d1/pose", pose("d1", 1))
    check_message_drone("vgf/status/x/y", pose("d1", 1))  # not a per-drone key: not checked
    with pytest.raises(ProtoError, match="does not match"):
        check_message_drone("vgf/d2/pose", pose("d1", 1))


def test_on_a_bus_the_mismatch_is_a_decode_error_and_a_bad_key_a_rejection() -> None:
    bus = FakeBus("planner")
    drones: Drones[Track] = Drones(Track, count=bus.count, log=bus.log)
    bus.subscribe(
        keys.any_drone("pose"), Pose, drones.route(lambda d, st, m: st.seqs.append(m.seq)), with_key=True
    )
    bus.inject("vgf/d2/pose", pose("d1", 1))  # refused by the bus before the dispatcher
    bus.inject("vgf/alive/pose", pose("d1", 2))  # refused by the dispatcher
    bus.inject("vgf/d1/pose", pose("d1", 3))
    c = bus.status().counters
    assert (c["decode_errors"], c[REJECTED], c["handler_errors"]) == (1, 1, 0)
    assert {d: st.seqs for d, st in drones.items()} == {"d1": [3]}
