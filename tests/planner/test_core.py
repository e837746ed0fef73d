"""PlannerCore without Zenoh: world coordinates, tiles, rejection, incremental replans against the oracle."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from services.planner.core import PlannerCore, TileRejected
from services.planner.costmap import CostmapConfig, build_weights
from services.planner.grid import BLOCKED, STRAIGHT
from tests.planner.oracle import assert_valid_path, oracle_cost

RES = 2.0
X0, Y0 = -50.0, 100.0
CFG = CostmapConfig(flight_altitude=20.0, safety_clearance=2.0, drone_radius=1.0)


@dataclass
class Map:
    heights: np.ndarray
    x0: float = X0
    y0: float = Y0
    res: float = RES
    version: int = 1


@dataclass
class Tile:
    heights: np.ndarray
    row0: int
    col0: int
    grid_rows: int
    grid_cols: int
    x0: float = X0
    y0: float = Y0
    res: float = RES
    version: int = 2


def centre(r: int, c: int) -> tuple[float, float]:
    return (X0 + (c + 0.5) * RES, Y0 + (r + 0.5) * RES)


def city(rng: np.random.Generator, h: int = 40, w: int = 50) -> np.ndarray:
    heights = np.zeros((h, w), dtype=np.float32)
    for _ in range(12):
        r, c = int(rng.integers(h)), int(rng.integers(w))
        heights[r : r + int(rng.integers(2, 6)), c : c + int(rng.integers(2, 6))] = rng.uniform(5, 60)
    heights[rng.random((h, w)) < 0.03] = np.nan
    return heights


def make_core(heights: np.ndarray, start=(1, 1), goal=(38, 48), cfg=CFG, clear=True) -> PlannerCore:  # type: ignore[no-untyped-def]
    """A core on ``heights`` with the drone at ``start`` and the goal set; ``clear``: both cells free."""
    heights = heights.copy()
    if clear:
        heights[start] = heights[goal] = 0.0
    core = PlannerCore(cfg)
    core.set_map(Map(heights))
    core.set_pose(*centre(*start))
    core.set_goal(*centre(*goal))
    return core


def test_nothing_to_plan_until_map_pose_and_goal() -> None:
    core = PlannerCore(CFG)
    assert core.plan() is None
    core.set_map(Map(np.zeros((10, 10), dtype=np.float32)))
    core.set_pose(*centre(0, 0))
    assert core.plan() is None
    core.set_goal(*centre(9, 9))
    assert core.plan() is not None


def test_path_in_world_coordinates_at_flight_altitude() -> None:
    core = make_core(np.zeros((40, 50), dtype=np.float32), start=(0, 0), goal=(0, 10))
    result = core.plan()
    assert result is not None and result.status == "ok" and result.reason == ""
    assert result.cost == pytest.approx(10 * RES)
    assert result.waypoints.shape == (11, 3)
    assert result.waypoints[0].tolist() == [X0 + 1.0, Y0 + 1.0, 20.0]
    assert result.waypoints[-1].tolist() == [X0 + 21.0, Y0 + 1.0, 20.0]
    assert result.replan_ms >= 0.0 and result.map_version == 1


def test_cost_equals_oracle_on_the_costmap() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        core = make_core(city(rng))
        result = core.plan()
        assert result is not None and core.weights is not None
        expected = oracle_cost(core.weights, (1, 1), (38, 48))
        if result.status == "ok":
            assert result.cost == pytest.approx(expected / STRAIGHT * RES, rel=1e-12)
            assert_valid_path(core.weights, result.cells, (1, 1), (38, 48))
        else:
            assert not math.isfinite(expected / STRAIGHT)


def test_tiles_and_moves_replan_incrementally_to_the_oracle_cost() -> None:
    """Random tiles (new buildings, removed buildings, unknown patches) and drone moves along the path:
    every replan equals Dijkstra on the costmap rebuilt from scratch for the final heights."""
    rng = np.random.default_rng(1)
    for _trial in range(15):
        heights = city(rng)
        core = make_core(heights)
        truth = heights.copy()
        truth[1, 1] = truth[38, 48] = 0.0
        pose = (1, 1)
        for _step in range(8):
            th, tw = int(rng.integers(1, 9)), int(rng.integers(1, 9))
            r0, c0 = int(rng.integers(0, 40 - th + 1)), int(rng.integers(0, 50 - tw + 1))
            block = np.full((th, tw), rng.choice([0.0, 10.0, 40.0, np.nan]), dtype=np.float32)
            core.apply_tile(Tile(block, r0, c0, 40, 50))
            truth[r0 : r0 + th, c0 : c0 + tw] = block
            result = core.plan()
            assert result is not None
            weights = build_weights(truth, RES, CFG)
            assert np.array_equal(core.weights, weights)
            expected = oracle_cost(weights, pose, (38, 48))
            if expected < 1 << 60:
                assert result.status == "ok"
                assert result.cost == pytest.approx(expected / STRAIGHT * RES, rel=1e-12)
                assert_valid_path(weights, result.cells, pose, (38, 48))
                k = min(3, len(result.cells) - 1)
                pose = (int(result.cells[k, 0]), int(result.cells[k, 1]))
                core.set_pose(*centre(*pose))
            else:
                assert result.status == "no-path" and result.cost == math.inf


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"res": 1.0}, "res"),
        ({"x0": X0 + 1.0}, "origin"),
        ({"grid_rows": 41}, "grid shape"),
        ({"row0": 38}, "row0/col0"),
        ({"heights": np.zeros((4,), dtype=np.float32)}, "heights"),
    ],
)
def test_bad_tile_is_rejected_and_the_map_kept(change, field) -> None:  # type: ignore[no-untyped-def]
    core = make_core(np.zeros((40, 50), dtype=np.float32))
    before = core.plan()
    weights = np.array(core.weights)
    tile = Tile(np.full((4, 4), 50.0, dtype=np.float32), 0, 0, 40, 50)
    for key, value in change.items():
        setattr(tile, key, value)
    with pytest.raises(TileRejected, match=field):
        core.apply_tile(tile)
    assert np.array_equal(core.weights, weights)
    assert core.counters.tiles_rejected == 1 and core.counters.tiles == 0
    after = core.plan()
    assert before is not None and after is not None and after.cost == before.cost and not after.changed


def test_tile_before_any_map_is_rejected() -> None:
    with pytest.raises(TileRejected, match="no map"):
        PlannerCore(CFG).apply_tile(Tile(np.zeros((2, 2), dtype=np.float32), 0, 0, 10, 10))


def test_no_path_reasons() -> None:
    heights = np.zeros((40, 50), dtype=np.float32)
    core = make_core(heights)
    core.apply_tile(Tile(np.full((40, 2), 50.0, dtype=np.float32), 0, 20, 40, 50))  # a wall
    result = core.plan()
    assert result is not None and result.status == "no-path" and result.reason == "goal unreachable"
    assert result.waypoints.shape == (0, 3) and result.cost == math.inf
    core.apply_tile(Tile(np.full((9, 9), 50.0, dtype=np.float32), 10, 2, 40, 50))  # a block
    core.set_pose(*centre(14, 6))  # 5 cells (10 m) deep: farther than the 3 cells (6 m) of the escape
    assert core.plan().reason == "start in an obstacle"  # type: ignore[union-attr]
    core.set_pose(*centre(0, 0))
    core.set_goal(*centre(14, 6))  # deep in the block: no free cell within the goal tolerance
    assert core.plan().reason == "goal in an obstacle"  # type: ignore[union-attr]
    core.set_goal(*centre(5, 21))  # in the wall: the nearest free cell the drone can reach is before it
    result = core.plan()
    assert result is not None and result.status == "ok" and "goal in an obstacle" in result.reason
    np.testing.assert_array_equal(result.cells[-1], [5, 19])
    core.set_goal(*centre(5, 23))  # behind the wall: free, and unreachable
    assert core.plan().reason == "goal unreachable"  # type: ignore[union-attr]
    core.set_goal(1e6, 0.0)
    assert core.plan().reason == "goal outside the map"  # type: ignore[union-attr]
    core.set_goal(*centre(5, 5))
    core.set_pose(-1e6, 0.0)
    assert core.plan().reason == "start outside the map"  # type: ignore[union-attr]


def test_a_drone_on_a_blocked_cell_escapes_to_the_nearest_free_cell() -> None:
    heights = np.zeros((40, 50), dtype=np.float32)
    core = make_core(heights, start=(10, 10))
    core.apply_tile(Tile(np.full((3, 3), 50.0, dtype=np.float32), 9, 9, 40, 50))  # appears under the drone
    assert core.weights is not None and core.weights[10, 10] == BLOCKED
    result = core.plan()
    assert result is not None and result.status == "ok" and result.reason.startswith("start in an obstacle")
    # the nearest unblocked cells are 2 cells away; (8, 10) is the first of them
    np.testing.assert_array_equal(result.cells[:3], [[10, 10], [9, 10], [8, 10]])
    assert_valid_path(core.weights, result.cells[2:], (8, 10), (38, 48))
    expected = 2 * RES + oracle_cost(core.weights, (8, 10), (38, 48)) / STRAIGHT * RES
    assert result.cost == pytest.approx(expected, rel=1e-12)
    assert result.escaped and not result.near_goal
    # the drone moves one cell: it escapes again from there, on the same search
    core.set_pose(*centre(9, 10))
    again = core.plan()
    assert again is not None and again.status == "ok"
    np.testing.assert_array_equal(again.cells[:2], [[9, 10], [8, 10]])
    # no escape with escape_m=0
    wall = np.where(np.arange(50) == 10, 50.0, 0.0).astype(np.float32)[None].repeat(40, 0)  # column 10
    off = make_core(wall, start=(10, 10), cfg=replace(CFG, escape_m=0.0), clear=False)
    assert off.plan().reason == "start in an obstacle"  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="escape_m"):
        CostmapConfig(escape_m=-1.0)


def test_a_blocked_goal_is_approached_until_the_map_frees_it() -> None:
    heights = np.zeros((40, 50), dtype=np.float32)
    core = make_core(heights, start=(1, 1), goal=(20, 20))
    core.apply_tile(Tile(np.full((3, 3), 50.0, dtype=np.float32), 19, 19, 40, 50))  # over the goal
    result = core.plan()
    assert result is not None and result.status == "ok" and "goal in an obstacle" in result.reason
    assert core.weights is not None
    # the path ends at the free cell nearest the goal (2 cells away; (18, 20) is the first of them)
    np.testing.assert_array_equal(result.cells[-1], [18, 20])
    assert_valid_path(core.weights, result.cells, (1, 1), (18, 20))
    assert result.cost == pytest.approx(oracle_cost(core.weights, (1, 1), (18, 20)) / STRAIGHT * RES)
    assert result.near_goal and not result.escaped
    # a wall across the map cuts the drone off from every free cell near the goal, then goes again
    core.apply_tile(Tile(np.full((1, 50), 50.0, dtype=np.float32), 17, 0, 40, 50))
    assert core.plan().reason == "goal in an obstacle"  # type: ignore[union-attr]
    core.apply_tile(Tile(np.zeros((1, 50), dtype=np.float32), 17, 0, 40, 50))
    np.testing.assert_array_equal(core.plan().cells[-1], [18, 20])  # type: ignore[union-attr]
    # the map frees the goal: the next plan goes to the goal itself
    core.apply_tile(Tile(np.zeros((3, 3), dtype=np.float32), 19, 19, 40, 50))
    result = core.plan()
    assert result is not None and result.status == "ok" and result.reason == ""
    np.testing.assert_array_equal(result.cells[-1], [20, 20])
    assert result.cost == pytest.approx(oracle_cost(core.weights, (1, 1), (20, 20)) / STRAIGHT * RES)
    # no substitute with goal_tolerance_m=0
    wall = np.where(np.arange(50) == 20, 50.0, 0.0).astype(np.float32)[None].repeat(40, 0)  # column 20
    off = make_core(wall, goal=(20, 20), cfg=replace(CFG, goal_tolerance_m=0.0), clear=False)
    assert off.plan().reason == "goal in an obstacle"  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="goal_tolerance_m"):
        CostmapConfig(goal_tolerance_m=float("nan"))


def test_changed_flag_only_when_the_plan_changes() -> None:
    core = make_core(np.zeros((40, 50), dtype=np.float32))
    first = core.plan()
    assert first is not None and first.changed
    assert not core.plan().changed  # type: ignore[union-attr]
    core.apply_tile(Tile(np.zeros((3, 3), dtype=np.float32), 30, 2, 40, 50))  # no weight changes
    assert not core.plan().changed  # type: ignore[union-attr]
    row = int(first.cells[len(first.cells) // 2, 0])
    col = int(first.cells[len(first.cells) // 2, 1])
    core.apply_tile(Tile(np.full((3, 3), 50.0, dtype=np.float32), max(0, row - 1), max(0, col - 1), 40, 50))
    assert core.plan().changed  # type: ignore[union-attr]


def test_new_prior_with_the_same_geometry_updates_incrementally() -> None:
    rng = np.random.default_rng(4)
    core = make_core(city(rng))
    core.plan()
    heights = city(rng)
    heights[1, 1] = heights[38, 48] = 0.0
    core.set_map(Map(heights, version=5))
    result = core.plan()
    assert result is not None and result.map_version == 5
    expected = oracle_cost(build_weights(heights, RES, CFG), (1, 1), (38, 48))
    if result.status == "ok":
        assert result.cost == pytest.approx(expected / STRAIGHT * RES, rel=1e-12)


def test_indoor_mode_plans_around_furniture() -> None:
    cfg = CostmapConfig(mode="indoor", drone_radius=0.2)
    heights = np.zeros((30, 30), dtype=np.float32)
    heights[5:25, 14:16] = 0.8  # a shelf taller than 0.5 m
    core = PlannerCore(cfg)
    core.set_map(Map(heights, x0=0.0, y0=0.0, res=0.1))
    core.set_pose(0.55, 1.55)  # cell (15, 5)
    core.set_goal(2.55, 1.55)  # cell (15, 25), straight across the shelf
    result = core.plan()
    assert result is not None and result.status == "ok"
    assert np.all(result.waypoints[:, 2] == 0.5)
    assert result.cost > 2.0 + 0.5  # around the shelf, not 2 m straight through it
