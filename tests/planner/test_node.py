"""The planner node on the FakeBus: real codec, no Zenoh."""

from __future__ import annotations

import logging
import math

import numpy as np

from proto import Goal, HeightMap, HeightMapTile, Path, Pose, Status, keys
from services.planner.config import PlannerConfig
from services.planner.node import PlannerNode
from services.runtime.config import RuntimeConfig
from services.runtime.testing import FakeBus

D = "d1"
RES = 2.0


def make(drone_id: str | None = D) -> tuple[FakeBus, PlannerNode]:
    bus = FakeBus("planner", "t0", drone_id)
    cfg = PlannerConfig(runtime=RuntimeConfig(service="planner", instance="t0", drone_id=drone_id))
    return bus, PlannerNode(bus, cfg)


def prior(h: int = 30, w: int = 40, drone: str = D) -> HeightMap:
    heights = np.zeros((h, w), dtype=np.float32)
    return HeightMap(
        drone_id=drone, version=1, x0=0.0, y0=0.0, res=RES, heights=heights,
        confidence=np.ones((h, w), dtype=np.float32),
    )  # fmt: skip


def tile(heights: np.ndarray, row0: int, col0: int, **over) -> HeightMapTile:  # type: ignore[no-untyped-def]
    fields = dict(
        drone_id=D, version=2, x0=0.0, y0=0.0, res=RES, grid_rows=30, grid_cols=40, row0=row0, col0=col0,
        heights=heights.astype(np.float32), confidence=np.ones(heights.shape, dtype=np.float32),
    )  # fmt: skip
    fields.update(over)
    return HeightMapTile(**fields)


def paths(bus: FakeBus) -> list[Path]:
    return bus.messages(keys.path_key(D), Path)


def start_planning(bus: FakeBus) -> None:
    bus.inject(keys.prior_key(D), prior())
    bus.inject(keys.pose_key(D), Pose(drone_id=D, seq=1, x=1.0, y=1.0, z=20.0, yaw=0.0))
    bus.inject(keys.goal_key(D), Goal(drone_id=D, goal_id=7, x=79.0, y=1.0, z=20.0))


def test_goal_pose_and_map_give_a_path() -> None:
    bus, _node = make()
    start_planning(bus)
    [path] = paths(bus)
    assert path.status == "ok" and path.goal_id == 7
    assert path.cost == 39 * RES
    assert path.waypoints[0].tolist() == [1.0, 1.0, 20.0] and path.waypoints[-1].tolist() == [79.0, 1.0, 20.0]


def test_tile_on_the_path_replans_and_publishes() -> None:
    bus, node = make()
    start_planning(bus)
    wall = np.full((5, 3), 50.0)
    bus.inject(keys.update_key(D), tile(wall, 0, 20))
    first, second = paths(bus)
    assert second.plan_seq > first.plan_seq and second.map_version == 2
    assert second.status == "ok" and second.cost > first.cost
    cols = np.floor(second.waypoints[:, 0] / RES).astype(int)
    rows = np.floor(second.waypoints[:, 1] / RES).astype(int)
    assert not np.any((rows < 5) & (cols >= 20) & (cols <= 22))  # around the wall
    weights = node.cores[D].weights
    assert weights is not None and np.all(weights[rows, cols] > 0)


def test_unchanged_plan_is_not_republished() -> None:
    bus, _node = make()
    start_planning(bus)
    bus.inject(keys.update_key(D), tile(np.zeros((3, 3)), 20, 5))  # far away, nothing changes
    bus.inject(keys.pose_key(D), Pose(drone_id=D, seq=2, x=1.2, y=1.3, z=20.0, yaw=0.0))  # same cell
    assert len(paths(bus)) == 1


def test_bad_tile_is_rejected_and_the_map_kept() -> None:
    bus, node = make()
    start_planning(bus)
    bus.inject(keys.update_key(D), tile(np.full((5, 3), 50.0), 0, 20, res=1.0))
    bus.inject(keys.update_key(D), tile(np.full((5, 3), 50.0), 0, 20, x0=10.0))
    bus.inject(keys.update_key(D), tile(np.full((5, 3), 50.0), 0, 20, grid_rows=31))
    assert len(paths(bus)) == 1
    [status] = bus.query(bus.status_key, Status)
    assert status.counters["tiles_rejected"] == 3
    assert node.cores[D].counters.tiles == 0


def test_no_path_is_published_with_infinite_cost() -> None:
    bus, _node = make()
    start_planning(bus)
    bus.inject(keys.update_key(D), tile(np.full((30, 2), 50.0), 0, 20))
    last = paths(bus)[-1]
    assert last.status == "no-path" and math.isinf(last.cost) and last.waypoints.shape == (0, 3)
    [status] = bus.query(bus.status_key, Status)
    assert status.counters["no_path"] == 1 and status.counters["plans_published"] == 2
    assert f"{D}.replan_ms" in status.metrics


def test_escape_and_near_goal_are_counted() -> None:
    bus, _node = make()
    start_planning(bus)  # drone in cell (0, 0), goal in cell (0, 39)
    bus.inject(keys.update_key(D), tile(np.full((2, 2), 50.0), 0, 0))  # a block under the drone
    escaped = paths(bus)[-1]
    assert escaped.status == "ok" and escaped.waypoints[0].tolist() == [1.0, 1.0, 20.0]
    # out along the row to (0, 2), the first of the nearest free cells, and on to the goal
    assert escaped.waypoints[1:3, :2].tolist() == [[3.0, 1.0], [5.0, 1.0]]
    bus.inject(keys.update_key(D), tile(np.full((1, 2), 50.0), 0, 38))  # a block over the goal
    near = paths(bus)[-1]
    assert near.status == "ok" and near.waypoints[-1].tolist() == [79.0, 3.0, 20.0]  # cell (1, 39)
    [status] = bus.query(bus.status_key, Status)
    assert status.counters["escapes"] == 2 and status.counters["near_goal"] == 1
    assert status.counters.get("no_path", 0) == 0


def test_serves_every_drone_without_a_drone_id() -> None:
    bus, node = make(None)
    for drone in ("a1", "b2"):
        bus.inject(keys.prior_key(drone), prior(drone=drone))
        bus.inject(keys.pose_key(drone), Pose(drone_id=drone, seq=1, x=1.0, y=1.0, z=20.0, yaw=0.0))
    bus.inject(keys.goal_key("b2"), Goal(drone_id="b2", goal_id=1, x=41.0, y=41.0, z=20.0))
    assert len(bus.messages(keys.path_key("b2"), Path)) == 1
    assert bus.messages(keys.path_key("a1"), Path) == []
    assert set(node.cores) == {"a1", "b2"}


def test_a_planner_without_a_map_recovers_it_from_map_height(caplog) -> None:
    """A (re)started planner that gets a goal and poses but no prior asks map/height once per
    map_query_s, plans on the reply (the mapper's refined map: a wall here) and stops asking. At INFO
    (what a service logs at), its log line takes a reply without an epoch."""
    caplog.set_level(logging.INFO)
    bus, node = make()
    refined = prior()
    refined.heights[:, 20] = 50.0  # a wall across the map the prior did not have ...
    refined.heights[25:, 20] = 0.0  # ... with a gap at the top
    asked: list[str] = []

    def answer(key: str, params: dict[str, str]):  # type: ignore[no-untyped-def]
        asked.append(key)
        return refined

    bus.inject(keys.goal_key(D), Goal(drone_id=D, goal_id=7, x=79.0, y=1.0, z=20.0))
    [waiting] = paths(bus)  # no mapper yet: nothing to plan on, but the goal is confirmed
    assert (waiting.status, waiting.goal_id, waiting.reason) == ("no-path", 7, "no map yet")
    assert bus.counters.get("maps_queried") == 1
    bus.clear()
    bus.declare_queryable(keys.height_key(D), answer)
    bus.inject(keys.pose_key(D), Pose(drone_id=D, seq=1, x=1.0, y=1.0, z=20.0, yaw=0.0))
    assert bus.counters.get("maps_queried") == 1  # rate-limited: the next try waits map_query_s
    node.track(D).last_query = -float("inf")
    bus.inject(keys.pose_key(D), Pose(drone_id=D, seq=2, x=1.0, y=1.0, z=20.0, yaw=0.0))
    assert asked == [keys.height_key(D)] and bus.counters.get("maps_recovered") == 1
    [path] = paths(bus)
    assert path.status == "ok" and path.cost > 39 * RES + 20  # around the wall, through the gap
    assert (path.waypoints[:, 1] >= 25 * RES).any()
    bus.inject(keys.pose_key(D), Pose(drone_id=D, seq=3, x=3.0, y=1.0, z=20.0, yaw=0.0))
    assert bus.counters.get("maps_queried") == 2 and asked == [keys.height_key(D)]  # has a map: no more


def make_cfg(**kw) -> tuple[FakeBus, PlannerNode]:  # type: ignore[no-untyped-def]
    bus = FakeBus("planner", "t0", D)
    cfg = PlannerConfig(runtime=RuntimeConfig(service="planner", instance="t0", drone_id=D), **kw)
    return bus, PlannerNode(bus, cfg)


def test_a_re_sent_goal_is_confirmed_without_a_fresh_search() -> None:
    bus, node = make()
    start_planning(bus)
    searches = node.core(D).counters.goals
    bus.clear()
    bus.inject(keys.goal_key(D), Goal(drone_id=D, goal_id=7, x=79.0, y=1.0, z=20.0))  # the client re-sends
    [again] = paths(bus)
    assert again.goal_id == 7 and again.status == "ok" and again.cost == 39 * RES
    assert node.core(D).counters.goals == searches and bus.counters.get("goals_repeated") == 1


def test_goals_faster_than_the_limit_are_refused_and_counted(caplog) -> None:  # type: ignore[no-untyped-def]
    bus, node = make_cfg(goal_min_interval_s=60.0)
    start_planning(bus)
    bus.inject(keys.goal_key(D), Goal(drone_id=D, goal_id=8, x=41.0, y=41.0, z=20.0))
    assert bus.counters.get("goals_rate_limited") == 1 and node.track(D).goal.goal_id == 7
    assert "refused" in caplog.text


def test_every_tile_is_answered_with_its_frame() -> None:
    bus, _ = make()
    start_planning(bus)
    bus.clear()
    far = np.full((2, 2), 0.0)
    bus.inject(keys.update_key(D), tile(far, 20, 30, frame_seq=11, frame_stamp=5.5, epoch=3))
    empty = np.zeros((0, 0))
    bus.inject(keys.update_key(D), tile(empty, 0, 0, frame_seq=12, frame_stamp=5.6, epoch=3))
    wall = np.full((30, 1), 99.0)
    wall[25:] = 0.0  # a wall across the straight way, a gap at the top
    bus.inject(keys.update_key(D), tile(wall, 0, 20, version=3, frame_seq=13, frame_stamp=5.7, epoch=3))
    got = [(p.status, p.frame_seq, p.frame_stamp, p.map_epoch) for p in paths(bus)]
    assert got == [("unchanged", 11, 5.5, 3), ("unchanged", 12, 5.6, 3), ("ok", 13, 5.7, 3)]
    assert paths(bus)[-1].cost > 39 * RES and paths(bus)[-1].map_version == 3


def test_tiles_of_an_older_mapper_epoch_are_dropped() -> None:
    bus, node = make()
    start_planning(bus)
    bus.inject(keys.update_key(D), tile(np.zeros((2, 2)), 0, 0, epoch=5, version=10))
    before = node.core(D).weights.copy()
    bus.inject(keys.update_key(D), tile(np.full((30, 1), 99.0), 0, 20, epoch=4, version=50))
    assert bus.counters.get("tiles_stale") == 1
    np.testing.assert_array_equal(node.core(D).weights, before)
    bus.inject(keys.update_key(D), tile(np.zeros((2, 2)), 0, 0, epoch=6, version=2))  # a restarted mapper
    assert node.track(D).map_epoch == 6 and bus.counters.get("tiles_stale") == 1


def test_a_whole_grid_tile_of_another_geometry_replaces_the_map() -> None:
    bus, node = make()
    start_planning(bus)
    big = np.zeros((60, 80))
    bus.inject(keys.update_key(D), tile(big, 0, 0, grid_rows=60, grid_cols=80, epoch=2, version=1))
    assert node.core(D).shape == (60, 80) and "tiles_rejected" not in bus.status().counters


def test_tiles_without_a_goal_are_said_once(caplog) -> None:  # type: ignore[no-untyped-def]
    bus, _ = make()
    bus.inject(keys.prior_key(D), prior())
    for _ in range(3):
        bus.inject(keys.update_key(D), tile(np.zeros((2, 2)), 0, 0))
    assert bus.counters.get("tiles_without_goal") == 3
    assert caplog.text.count("has no goal") == 1 and not paths(bus)


def test_the_goal_survives_a_planner_restart(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bus, _ = make_cfg(state_dir=str(tmp_path))
    start_planning(bus)
    bus2, node2 = make_cfg(state_dir=str(tmp_path))  # a new process: no goal from the client
    assert node2.track(D).goal.goal_id == 7 and bus2.counters.get("goals_restored") == 1
    bus2.inject(keys.prior_key(D), prior())
    bus2.inject(keys.pose_key(D), Pose(drone_id=D, seq=1, x=1.0, y=1.0, z=20.0, yaw=0.0))
    [path] = paths(bus2)
    assert path.status == "ok" and path.goal_id == 7 and path.cost == 39 * RES
