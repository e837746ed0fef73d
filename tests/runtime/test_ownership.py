"""Rendezvous ownership of drones over live instances: one owner, minimal movement, balance, pins; and the
runtime's liveliness watcher over real Zenoh."""

from __future__ import annotations

import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.runtime.ownership import Ownership, rendezvous_owner, score
from services.runtime.service import Service
from services.runtime.testing import FakeBus
from tests.conftest import client_config, wait_until

ids = st.from_regex(r"[a-z][a-z0-9]{0,7}", fullmatch=True)


def test_score_is_stable_across_processes():
    # blake2b, not Python's salted hash(): every process computes the same owner
    assert score("mapper-a", "d1") == 0x96587E2463D69791  # the documented rule, pinned
    assert rendezvous_owner("d1", ["a", "b", "c"]) == rendezvous_owner("d1", ["c", "b", "a"])


@settings(max_examples=200, deadline=None)
@given(drone=ids, instances=st.sets(ids, min_size=1, max_size=6), joiner=ids)
def test_one_owner_and_only_the_joiners_drones_move(drone, instances, joiner):
    before = rendezvous_owner(drone, instances)
    assert before in instances
    after = rendezvous_owner(drone, instances | {joiner})
    assert after in (before, joiner)  # a join moves a drone only to the newcomer


@settings(max_examples=200, deadline=None)
@given(drone=ids, instances=st.sets(ids, min_size=2, max_size=6))
def test_only_the_leavers_drones_move(drone, instances):
    before = rendezvous_owner(drone, instances)
    for gone in instances:
        after = rendezvous_owner(drone, instances - {gone})
        if gone != before:
            assert after == before
        else:
            assert after != gone and after in instances


def test_balance_over_three_instances():
    drones = [f"d{i}" for i in range(3000)]
    share = Ownership("m0").share([])  # empty members view
    assert share == {"m0": []}
    own = Ownership("m0")
    own.update({"m0", "m1", "m2"})
    share = own.share(drones)
    counts = sorted(len(v) for v in share.values())
    assert sum(counts) == 3000
    assert counts[0] >= 900 and counts[-1] <= 1100, counts  # each within 10% of 1000


def test_pins_win_while_the_pinned_instance_lives():
    own = Ownership("m0", assign={"d7": "m2"})
    own.update({"m1", "m2"})
    assert own.owner("d7") == "m2" and not own.owns("d7")
    own.update({"m1"})  # m2 gone: the hash decides among m0, m1
    assert own.owner("d7") == rendezvous_owner("d7", {"m0", "m1"})
    assert own.members == {"m0", "m1"}


def test_update_counts_generations_and_keeps_itself():
    own = Ownership("me")
    assert not own.update(set())  # itself only: no change
    assert own.update({"other"}) and own.generation == 1
    assert own.members == {"me", "other"}
    assert not own.update({"other", "me"})


def test_accepts_key_refuses_other_owners_drones_only():
    own = Ownership("m0")
    own.update({"m0", "m1"})
    mine = next(d for d in (f"d{i}" for i in range(100)) if own.owns(d))
    theirs = next(d for d in (f"d{i}" for i in range(100)) if not own.owns(d))
    assert own.accepts_key(f"vgf/{mine}/camera/frame")
    assert not own.accepts_key(f"vgf/{theirs}/camera/frame")
    assert own.accepts_key("vgf/status/mapper/m1")  # not a drone key


def test_fakebus_key_filter_counts_not_owned():
    bus = FakeBus("mapper", instance="m0")
    got: list[str] = []
    bus.subscribe("vgf/*/pose", None, lambda m, k: got.append(k), with_key=True)
    bus.key_filter = lambda key: "/d1/" in key
    bus.inject("vgf/d1/pose", b"x")
    bus.inject("vgf/d2/pose", b"x")
    assert got == ["vgf/d1/pose"]
    assert bus.status().counters["not_owned"] == 1
    bus.set_drones_source(lambda: {"d1": 4})
    st_ = bus.status()
    assert st_.drones == {"d1": 4} and st_.metrics["drones_owned"] == 1.0


@pytest.mark.integration
def test_watch_instances_sees_joins_and_leaves_over_zenoh(zenoh_router):
    seen: list[frozenset[str]] = []
    lock = threading.Lock()

    def on_change(members: frozenset[str]) -> None:
        with lock:
            seen.append(members)

    def last() -> frozenset[str]:
        with lock:
            return seen[-1] if seen else frozenset()

    with Service(client_config(zenoh_router, "mapper", "w0")) as a:
        a.watch_instances("mapper", on_change)
        assert wait_until(lambda: last() == {"w0"}, 10)
        b = Service(client_config(zenoh_router, "mapper", "w1"))
        try:
            assert wait_until(lambda: last() == {"w0", "w1"}, 10), seen
            with Service(client_config(zenoh_router, "planner", "p0")):
                pass  # another service's token is not a member
        finally:
            b.close()
        assert wait_until(lambda: last() == {"w0"}, 10), seen
        assert all("p0" not in m for m in seen)
