"""Moving AI maps: the .scen optimal lengths (octile, sqrt 2 diagonals, no corner cutting)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.planner.dstar import AStar, DStarLite
from services.planner.dstar_ref import DStarLiteRef
from services.planner.grid import BLOCKED, INF, STRAIGHT, UNIT_WEIGHT, path_cost
from tests.planner.oracle import assert_valid_path

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "movingai"
RTOL = 1e-4  # the .scen lengths are printed with about 6 significant digits

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"Moving AI data not found at {DATA}")


def load_map(name: str) -> np.ndarray:
    """The .map grid as weights: '.' traversable, everything else ('@', 'T', ...) blocked."""
    lines = (DATA / name).read_text().splitlines()
    h = int(lines[1].split()[1])
    w = int(lines[2].split()[1])
    assert lines[3].strip() == "map"
    rows = [line.rstrip("\n")[:w] for line in lines[4 : 4 + h]]
    grid = np.array([list(r) for r in rows])
    assert grid.shape == (h, w)
    return np.where(np.isin(grid, [".", "G"]), UNIT_WEIGHT, BLOCKED).astype(np.int32)


def load_scen(name: str) -> list[tuple[tuple[int, int], tuple[int, int], float]]:
    """(start (row, col), goal (row, col), optimal length) per scenario; x is the column, y the row."""
    out = []
    for line in (DATA / f"{name}.scen").read_text().splitlines()[1:]:
        parts = line.split("\t")
        if len(parts) < 9:
            continue
        sx, sy, gx, gy = (int(p) for p in parts[4:8])
        out.append(((sy, sx), (gy, gx), float(parts[8])))
    return out


def test_rmtst01_every_scenario_compiled_dstar_and_astar() -> None:
    weights = load_map("rmtst01.map")
    scens = load_scen("rmtst01.map")
    assert len(scens) > 400
    astar = AStar(weights)
    unreachable = 0
    for start, goal, optimal in scens:
        d = DStarLite(weights, start, goal)
        if optimal == 0 and start != goal:  # GPPC marks unsolvable instances with length 0
            unreachable += 1
            assert d.plan() == "no-path" and d.path().shape == (0, 2)
            assert astar.search(start, goal) == d.cost == INF
            continue
        assert d.plan() == "ok", (start, goal)
        assert d.cost_cells == pytest.approx(optimal, rel=RTOL), (start, goal)
        path = d.path()
        assert_valid_path(weights, path, start, goal)
        assert path_cost(weights, path) == d.cost
        assert astar.search(start, goal) == d.cost
    assert unreachable == 2


def test_rmtst01_sample_reference() -> None:
    weights = load_map("rmtst01.map")
    scens = load_scen("rmtst01.map")
    for start, goal, optimal in scens[:: max(1, len(scens) // 25)]:
        if optimal == 0:
            continue
        ref = DStarLiteRef(weights, start, goal)
        assert ref.plan() == "ok"
        assert ref.cost / STRAIGHT == pytest.approx(optimal, rel=RTOL)


def test_across_the_cape_sample() -> None:
    """Every 100th scenario, from short to the longest buckets (about 1180 cells)."""
    weights = load_map("AcrosstheCape.map")
    scens = load_scen("AcrosstheCape.map")
    assert weights.shape == (768, 768)
    sample = scens[::100] + scens[-2:]
    for start, goal, optimal in sample:
        d = DStarLite(weights, start, goal)
        assert d.plan() == "ok"
        assert d.cost_cells == pytest.approx(optimal, rel=RTOL), (start, goal)
        path = d.path()
        assert_valid_path(weights, path, start, goal)


def test_across_the_cape_replan_after_moves_keeps_optimal_cost() -> None:
    """Flying along a long path and replanning from each new cell keeps the remaining cost exact."""
    weights = load_map("AcrosstheCape.map")
    start, goal, optimal = load_scen("AcrosstheCape.map")[-1]
    d = DStarLite(weights, start, goal)
    d.plan()
    path = d.path()
    astar = AStar(weights)
    for k in (50, 300, 700):
        d.move_start(tuple(int(x) for x in path[k]))
        d.plan()
        assert d.cost == astar.search(tuple(int(x) for x in path[k]), goal)
