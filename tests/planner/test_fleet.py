"""Planner instances sharing a fleet (--fleet.shard) on the FakeBus: ownership, the refused drones of
other owners, and the goal handed over when a drone moves."""

from __future__ import annotations

import numpy as np

from proto import Goal, Pose, keys
from services.planner.config import PlannerConfig
from services.planner.node import PlannerNode
from services.runtime.config import FleetConfig, RuntimeConfig
from services.runtime.ownership import rendezvous_owner
from services.runtime.testing import FakeBus
from tests.planner.test_node import prior


def make(instance: str) -> tuple[FakeBus, PlannerNode]:
    bus = FakeBus("planner", instance)
    cfg = PlannerConfig(
        runtime=RuntimeConfig(service="planner", instance=instance), fleet=FleetConfig(shard=True)
    )
    return bus, PlannerNode(bus, cfg)


def drone_of(owner: str, members: set[str]) -> str:
    return next(d for d in (f"d{i}" for i in range(200)) if rendezvous_owner(d, members) == owner)


def test_a_drone_moves_to_its_new_owner_with_its_goal():
    b0, n0 = make("p0")
    b1, n1 = make("p1")
    b1.query = b0.query  # type: ignore[method-assign]  # one network: p1's takeover query reaches p0
    d = drone_of("p1", {"p0", "p1"})
    goal = Goal(drone_id=d, goal_id=7, x=70.0, y=30.0, z=20.0)
    b0.inject(keys.prior_key(d), prior(drone=d))
    b0.inject(keys.goal_key(d), goal)  # p0 alone: it owns every drone
    assert n0.served() == {d: 1}
    for b in (b0, b1):
        b.set_instances("planner", {"p0", "p1"})
    assert n0.served() == {}  # p1 owns d now: p0 no longer serves it (but still holds it)
    b0.inject(keys.pose_key(d), Pose(drone_id=d, seq=1, x=5.0, y=5.0, z=20.0, yaw=0.0))
    assert b0.status().counters["not_owned"] == 1
    b1.inject(keys.pose_key(d), Pose(drone_id=d, seq=2, x=5.0, y=5.0, z=20.0, yaw=0.0))
    tr = n1.tracks[d]
    assert tr.goal is not None and tr.goal.goal_id == 7 and (tr.goal.x, tr.goal.y) == (70.0, 30.0)
    assert d not in n0.drones  # released by the handoff query
    assert b1.status().counters["handoffs_in"] == 1 and b0.status().counters["handoffs_out"] == 1
    assert set(b1.status().drones or {}) == {d}
    assert not (b0.status().drones or {})


def test_a_drone_without_live_holder_waits_for_the_clients_goal():
    b1, n1 = make("p1")
    b1.set_instances("planner", {"p1"})
    d = "d3"
    b1.inject(keys.pose_key(d), Pose(drone_id=d, seq=1, x=5.0, y=5.0, z=20.0, yaw=0.0))
    assert n1.tracks[d].goal is None
    assert b1.status().counters["takeovers_without_state"] == 1
    b1.inject(keys.goal_key(d), Goal(drone_id=d, goal_id=1, x=9.0, y=9.0, z=20.0))
    assert n1.tracks[d].goal is not None


def test_the_shares_of_two_planners_are_disjoint_and_cover_the_fleet():
    b0, n0 = make("p0")
    b1, n1 = make("p1")
    for b in (b0, b1):
        b.set_instances("planner", {"p0", "p1"})
    drones = [f"d{i}" for i in range(40)]
    for d in drones:
        g = Goal(drone_id=d, goal_id=1, x=10.0, y=10.0, z=20.0)
        b0.inject(keys.goal_key(d), g)
        b1.inject(keys.goal_key(d), g)
    s0, s1 = set(n0.served()), set(n1.served())
    assert s0.isdisjoint(s1) and s0 | s1 == set(drones)
    assert 10 <= len(s0) <= 30
    c0, c1 = b0.status().counters, b1.status().counters
    assert c0["not_owned"] + c1["not_owned"] == len(drones)
    assert np.isfinite([len(s0), len(s1)]).all()
