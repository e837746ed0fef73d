"""Service logic on the in-memory FakeBus: the same delivery path as the Zenoh runtime, no network."""

from __future__ import annotations

import pytest

from proto import Goal, Message, Pose, ProtoError, Status, encode, keys
from services.runtime.testing import FakeBus, key_matches


def pose(drone: str = "d1", seq: int = 1) -> Pose:
    return Pose(drone_id=drone, seq=seq, x=float(seq), y=0.0, z=10.0, yaw=0.0, stamp=1.0)


def test_handler_outputs_are_published_and_routed():
    bus = FakeBus("echo", drone_id="d1")
    seen: list[Pose] = []
    bus.subscribe(keys.pose_key("d1"), Pose, lambda m: [("vgf/d1/echo", m)])
    bus.subscribe("vgf/d1/echo", Pose, seen.append)
    bus.inject(keys.pose_key("d1"), pose(seq=5))
    assert [m.seq for m in seen] == [5]
    assert bus.messages("vgf/d1/echo", Pose) == [pose(seq=5)]
    c = bus.counters.snapshot()
    assert (c["received"], c["published"], c["decode_errors"], c["handler_errors"]) == (1, 1, 0, 0)


def test_garbage_is_counted_and_dropped_and_valid_messages_still_flow():
    bus = FakeBus()
    seen: list[int] = []
    bus.subscribe(keys.any_drone("pose"), Pose, lambda m: seen.append(m.seq))
    bus.inject("vgf/d1/pose", b"\x00garbage")
    bus.inject("vgf/d1/pose", encode(Goal(drone_id="d1", goal_id=1, x=0.0, y=0.0, z=0.0)))  # wrong type
    bus.inject("vgf/d2/pose", pose("d1", 2))  # drone id does not match the key
    bus.inject("vgf/d1/pose", pose("d1", 3))
    assert seen == [3]
    assert bus.counters.get("decode_errors") == 3
    assert bus.counters.get("received") == 4


def test_handler_errors_are_counted_not_raised():
    bus = FakeBus()

    def boom(msg: Pose) -> None:
        raise RuntimeError("bug")

    bus.subscribe("vgf/d1/pose", Pose, boom)
    bus.inject("vgf/d1/pose", pose())
    bus.inject("vgf/d1/pose", pose())
    assert bus.counters.get("handler_errors") == 2
    assert len(bus.latency) == 2


def test_raw_and_any_type_subscriptions():
    bus = FakeBus()
    raw: list[bytes] = []
    anything: list[Message] = []
    bus.subscribe("vgf/**", None, raw.append)
    bus.subscribe("vgf/**", Message, anything.append, with_key=False)
    bus.inject("vgf/d1/plan/goal", Goal(drone_id="d1", goal_id=4, x=1.0, y=2.0, z=3.0))
    assert len(raw) == 1 and isinstance(raw[0], bytes)
    assert isinstance(anything[0], Goal) and anything[0].goal_id == 4


def test_with_key_passes_the_concrete_key():
    bus = FakeBus()
    got: list[tuple[int, str]] = []
    bus.subscribe(keys.any_drone("pose"), Pose, lambda m, k: got.append((m.seq, k)), with_key=True)
    bus.inject("vgf/d7/pose", pose("d7", 9))
    assert got == [(9, "vgf/d7/pose")]


def test_status_query_answers_counters_and_metrics():
    bus = FakeBus("mapper", "m1", drone_id="d1")
    bus.subscribe("vgf/d1/pose", Pose, lambda m: None)
    bus.inject("vgf/d1/pose", pose())
    bus.inject("vgf/d1/pose", b"junk")
    bus.count("frames_fused", 3)
    bus.set_metric("infer_ms", 12.5)
    (st,) = bus.query("vgf/status/mapper/*", Status)
    assert (st.service, st.instance, st.drone_id) == ("mapper", "m1", "d1")
    assert st.counters["received"] == 2 and st.counters["decode_errors"] == 1
    assert st.counters["frames_fused"] == 3 and st.metrics == {"infer_ms": 12.5}
    assert st.latency_p95_ms >= st.latency_p50_ms >= 0.0


def test_queryable_reply_keys():
    bus = FakeBus()

    def answer(key: str, params: dict[str, str]) -> Goal:
        return Goal(drone_id="d3", goal_id=1, x=0.0, y=0.0, z=float(params.get("z", 0)))

    bus.declare_queryable("vgf/*/plan/goal", answer)
    (g,) = bus.query("vgf/d3/plan/goal?z=7", Goal)
    assert (g.drone_id, g.z) == ("d3", 7.0)
    with pytest.raises(ValueError, match="wildcard"):
        bus.query("vgf/*/plan/goal", Goal)


def test_publishing_an_invalid_message_raises():
    bus = FakeBus()
    with pytest.raises(ProtoError):
        bus.publish("vgf/d1/pose", "not a message")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        bus.publish("vgf/*/pose", pose())


def test_key_matches():
    assert key_matches("vgf/*/pose", "vgf/d1/pose")
    assert key_matches("vgf/**", "vgf/d1/map/update")
    assert not key_matches("vgf/*/pose", "vgf/d1/map/update")
