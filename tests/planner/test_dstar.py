"""D* Lite (compiled and reference) and A* against scipy's Dijkstra on the same graph."""

from __future__ import annotations

import numpy as np
import pytest

from services.planner.dstar import AStar, DStarLite
from services.planner.dstar_ref import DStarLiteRef
from services.planner.grid import BLOCKED, DIAGONAL, INF, STRAIGHT, UNIT_WEIGHT, path_cost
from tests.planner.oracle import (
    assert_valid_path,
    check_invariants,
    oracle_cost,
    random_free_cell,
    random_weights,
)


def _random_change(rng: np.random.Generator, weights: np.ndarray):  # type: ignore[no-untyped-def]
    """A random map change: a few cells or a block set to obstacle, free or a higher cost."""
    h, w = weights.shape
    if rng.random() < 0.5:
        k = int(rng.integers(1, 10))
        rows, cols = rng.integers(0, h, k), rng.integers(0, w, k)
        vals = rng.choice([BLOCKED, UNIT_WEIGHT, 2000], size=k)
    else:
        bh, bw = int(rng.integers(1, min(8, h + 1))), int(rng.integers(1, min(8, w + 1)))
        r0, c0 = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
        rr, cc = np.mgrid[r0 : r0 + bh, c0 : c0 + bw]
        rows, cols = rr.ravel(), cc.ravel()
        vals = np.full(rows.size, rng.choice([BLOCKED, UNIT_WEIGHT, 1500]))
    return rows, cols, vals


def _next_start(rng: np.random.Generator, planner, weights):  # type: ignore[no-untyped-def]
    """Move along the current path a few cells (like a flying drone), or jump somewhere."""
    path = planner.path()
    if len(path) > 1 and rng.random() < 0.7:
        return tuple(int(x) for x in path[min(int(rng.integers(1, 4)), len(path) - 1)])
    return random_free_cell(rng, weights)


def _check(planner, weights, start, goal) -> None:  # type: ignore[no-untyped-def]
    expected = oracle_cost(weights, start, goal)
    status = planner.plan()
    assert planner.cost == expected, f"cost {planner.cost} != oracle {expected}"
    assert status == ("ok" if expected < INF else "no-path")
    path = planner.path()
    if expected < INF:
        assert_valid_path(weights, path, start, goal)
        assert path_cost(weights, path) == expected
    else:
        assert path.shape == (0, 2)


def test_straight_and_diagonal_costs() -> None:
    w = np.full((5, 5), UNIT_WEIGHT, dtype=np.int32)
    d = DStarLite(w, (0, 0), (4, 4))
    assert d.plan() == "ok"
    assert d.cost == 4 * DIAGONAL
    assert d.cost_cells == pytest.approx(4 * np.sqrt(2), rel=1e-6)
    d2 = DStarLite(w, (0, 0), (0, 4))
    d2.plan()
    assert d2.cost == 4 * STRAIGHT


def test_no_corner_cutting() -> None:
    # Two blocked cells touching at a corner: the diagonal between them is forbidden.
    w = np.full((3, 3), UNIT_WEIGHT, dtype=np.int32)
    w[0, 1] = BLOCKED
    d = DStarLite(w, (0, 0), (1, 1))
    d.plan()
    assert d.cost == 2 * STRAIGHT  # not DIAGONAL: (0,0)->(1,1) would pass the corner of (0,1)
    w[1, 0] = BLOCKED
    d = DStarLite(w, (0, 0), (1, 1))
    assert d.plan() == "no-path"
    assert d.cost == INF


@pytest.mark.parametrize("impl", [DStarLite, DStarLiteRef])
def test_no_path_statuses(impl) -> None:  # type: ignore[no-untyped-def]
    w = np.full((10, 10), UNIT_WEIGHT, dtype=np.int32)
    w[:, 5] = BLOCKED  # a wall
    d = impl(w, (2, 2), (7, 8))
    assert d.plan() == "no-path" and d.cost == INF and d.path().shape == (0, 2)
    w2 = np.full((10, 10), UNIT_WEIGHT, dtype=np.int32)
    w2[2, 2] = BLOCKED
    assert impl(w2, (2, 2), (7, 8)).plan() == "no-path"  # start in an obstacle
    assert impl(w2, (7, 8), (2, 2)).plan() == "no-path"  # goal in an obstacle
    # The wall opens: the same instance finds the path.
    d.update_cells(np.array([5]), np.array([5]), np.array([UNIT_WEIGHT]))
    assert d.plan() == "ok"
    w3 = w.copy()
    w3[5, 5] = UNIT_WEIGHT
    assert d.cost == oracle_cost(w3, (2, 2), (7, 8))


def test_start_equals_goal() -> None:
    w = np.full((4, 4), UNIT_WEIGHT, dtype=np.int32)
    d = DStarLite(w, (1, 1), (1, 1))
    assert d.plan() == "ok" and d.cost == 0
    assert d.path().tolist() == [[1, 1]]


def test_bad_inputs_raise_value_error() -> None:
    w = np.full((4, 4), UNIT_WEIGHT, dtype=np.int32)
    with pytest.raises(ValueError, match="outside"):
        DStarLite(w, (0, 0), (4, 0))
    with pytest.raises(ValueError, match="weight 500"):
        DStarLite(np.full((4, 4), 500, dtype=np.int32), (0, 0), (1, 1))
    d = DStarLite(w, (0, 0), (3, 3))
    with pytest.raises(ValueError, match="outside"):
        d.update_cells(np.array([9]), np.array([0]), np.array([0]))
    with pytest.raises(ValueError, match="does not fit"):
        d.update_region(3, 3, np.zeros((2, 2), dtype=np.int32))


def test_compiled_matches_oracle_over_change_sequences() -> None:
    """300 seeded random grids, each with 6 rounds of map changes and drone moves."""
    rng = np.random.default_rng(1234)
    for _trial in range(300):
        h, w = int(rng.integers(20, 61)), int(rng.integers(20, 61))
        weights = random_weights(rng, h, w)
        start, goal = random_free_cell(rng, weights), random_free_cell(rng, weights)
        d = DStarLite(weights, start, goal)
        _check(d, weights, start, goal)
        for _round in range(6):
            rows, cols, vals = _random_change(rng, weights)
            d.update_cells(rows, cols, vals)
            weights[rows, cols] = vals
            if rng.random() < 0.8:
                start = _next_start(rng, d, weights)
                d.move_start(start)
            _check(d, weights, start, goal)
        assert np.array_equal(d.weights, weights)


def test_reference_matches_oracle_over_change_sequences() -> None:
    rng = np.random.default_rng(99)
    for _trial in range(60):
        h, w = int(rng.integers(8, 25)), int(rng.integers(8, 25))
        weights = random_weights(rng, h, w)
        start, goal = random_free_cell(rng, weights), random_free_cell(rng, weights)
        ref = DStarLiteRef(weights, start, goal)
        _check(ref, weights, start, goal)
        for _round in range(5):
            rows, cols, vals = _random_change(rng, weights)
            ref.update_cells(rows, cols, vals)
            weights[rows, cols] = vals
            start = _next_start(rng, ref, weights)
            ref.move_start(start)
            _check(ref, weights, start, goal)


def test_compiled_and_reference_agree_and_keep_invariants() -> None:
    """Small grids: same costs, and after every plan rhs is consistent everywhere (but the goal)
    and the open list holds exactly the inconsistent cells, in both implementations."""
    rng = np.random.default_rng(7)
    for _trial in range(80):
        h, w = int(rng.integers(5, 16)), int(rng.integers(5, 16))
        weights = random_weights(rng, h, w)
        start, goal = random_free_cell(rng, weights), random_free_cell(rng, weights)
        d, ref = DStarLite(weights, start, goal), DStarLiteRef(weights, start, goal)
        for _round in range(5):
            d.plan()
            ref.plan()
            assert d.cost == ref.cost == oracle_cost(weights, start, goal)
            check_invariants(weights, d.g, d.rhs, d.queued(), goal)
            g_ref = np.array([[ref.g_of((r, c)) for c in range(w)] for r in range(h)], dtype=np.int64)
            rhs_ref = np.array([[ref.rhs_of((r, c)) for c in range(w)] for r in range(h)], dtype=np.int64)
            check_invariants(weights, g_ref, rhs_ref, ref.queued(), goal)
            rows, cols, vals = _random_change(rng, weights)
            d.update_cells(rows, cols, vals)
            ref.update_cells(rows, cols, vals)
            weights[rows, cols] = vals
            check_invariants(weights, d.g, d.rhs, d.queued(), goal)
            start = random_free_cell(rng, weights)
            d.move_start(start)
            ref.move_start(start)


def test_queued_keys_are_lower_bounds_after_moves() -> None:
    """km keeps every stored key <= the key computed now (what makes the lazy refresh correct)."""
    rng = np.random.default_rng(3)
    for _trial in range(30):
        weights = random_weights(rng, 30, 30)
        start, goal = random_free_cell(rng, weights), random_free_cell(rng, weights)
        d = DStarLite(weights, start, goal)
        d.plan()
        for _ in range(4):
            start = random_free_cell(rng, weights)
            d.move_start(start)
            rows, cols, vals = _random_change(rng, weights)
            d.update_cells(rows, cols, vals)
            weights[rows, cols] = vals
            for (r, c), key in d.queued().items():
                m = min(int(d.g[r, c]), int(d.rhs[r, c]))
                dr, dc = abs(r - start[0]), abs(c - start[1])
                hval = DIAGONAL * min(dr, dc) + STRAIGHT * (max(dr, dc) - min(dr, dc))
                assert key <= (m + hval + d.km, m)
            d.plan()
            assert d.cost == oracle_cost(weights, start, goal)


def test_update_region_equals_update_cells() -> None:
    rng = np.random.default_rng(5)
    weights = random_weights(rng, 40, 40)
    start, goal = (0, 0), (39, 39)
    weights[start] = weights[goal] = UNIT_WEIGHT
    a, b = DStarLite(weights, start, goal), DStarLite(weights, start, goal)
    a.plan()
    b.plan()
    block = np.where(rng.random((9, 9)) < 0.5, BLOCKED, UNIT_WEIGHT).astype(np.int32)
    assert a.update_region(10, 12, block) > 0
    rr, cc = np.mgrid[10:19, 12:21]
    b.update_cells(rr.ravel(), cc.ravel(), block.ravel())
    weights[10:19, 12:21] = block
    assert np.array_equal(a.weights, weights) and np.array_equal(b.weights, weights)
    a.plan()
    b.plan()
    assert a.cost == b.cost == oracle_cost(weights, start, goal)
    assert a.update_region(10, 12, block) == 0  # nothing changes


def test_repeated_cell_in_one_update_last_value_wins() -> None:
    w = np.full((6, 6), UNIT_WEIGHT, dtype=np.int32)
    d = DStarLite(w, (0, 0), (5, 5))
    d.plan()
    d.update_cells(np.array([2, 2]), np.array([3, 3]), np.array([BLOCKED, 2000]))
    assert d.weights[2, 3] == 2000


def test_astar_matches_oracle() -> None:
    rng = np.random.default_rng(11)
    for _trial in range(200):
        h, w = int(rng.integers(10, 61)), int(rng.integers(10, 61))
        weights = random_weights(rng, h, w)
        astar = AStar(weights)
        for _ in range(3):
            start, goal = random_free_cell(rng, weights), random_free_cell(rng, weights)
            if rng.random() < 0.1:
                weights[start] = BLOCKED
                astar.set_weights(weights)
            expected = oracle_cost(weights, start, goal)
            assert astar.search(start, goal) == expected
            if expected < INF:
                path = astar.path()
                assert_valid_path(weights, path, start, goal)
                assert path_cost(weights, path) == expected
