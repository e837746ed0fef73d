"""Test helpers: the scipy Dijkstra oracle, random grids and the D* Lite invariant checks."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from services.planner.grid import BLOCKED, INF, UNIT_WEIGHT, to_csgraph


def oracle_costs(weights: NDArray[np.integer], goal: tuple[int, int]) -> NDArray[np.int64]:
    """Exact cost (integer units) from every cell to ``goal``, ``INF`` where unreachable; (H, W)."""
    h, w = weights.shape
    dist = dijkstra(to_csgraph(weights), indices=goal[0] * w + goal[1])
    out = np.full(h * w, INF, dtype=np.int64)
    ok = np.isfinite(dist)
    out[ok] = np.rint(dist[ok]).astype(np.int64)
    if weights[goal] == BLOCKED:
        out[:] = INF
    return out.reshape(h, w)


def oracle_cost(weights: NDArray[np.integer], start: tuple[int, int], goal: tuple[int, int]) -> int:
    if weights[start] == BLOCKED or weights[goal] == BLOCKED:
        return INF
    return int(oracle_costs(weights, goal)[start])


def random_weights(
    rng: np.random.Generator, h: int, w: int, p_block: float = 0.25, p_unknown: float = 0.15
) -> NDArray[np.int32]:
    """Random obstacles (single cells and rectangles) and cells at 1.5x-3x cost."""
    weights = np.full((h, w), UNIT_WEIGHT, dtype=np.int32)
    u = rng.random((h, w))
    weights[u < p_unknown] = rng.choice([1500, 2000, 3000], size=int((u < p_unknown).sum()))
    weights[rng.random((h, w)) < p_block * 0.5] = BLOCKED
    for _ in range(int(rng.integers(0, 1 + (h * w) // 150))):
        r, c = int(rng.integers(h)), int(rng.integers(w))
        weights[r : r + int(rng.integers(1, 6)), c : c + int(rng.integers(1, 6))] = BLOCKED
    return weights


def random_free_cell(rng: np.random.Generator, weights: NDArray[np.integer]) -> tuple[int, int]:
    free = np.argwhere(weights != BLOCKED)
    if len(free) == 0:
        return (0, 0)
    r, c = free[int(rng.integers(len(free)))]
    return (int(r), int(c))


def expected_rhs(weights: NDArray[np.integer], g: NDArray[np.int64]) -> NDArray[np.int64]:
    """min over successors of c(s, s') + g(s') for every cell (``INF`` without a finite one); (H, W)."""
    csr = to_csgraph(weights).tocsr()
    gflat = g.ravel()
    gv = gflat[csr.indices]
    vals = np.where(gv >= INF, INF, np.rint(csr.data).astype(np.int64) + gv)
    out = np.full(gflat.size, INF, dtype=np.int64)
    counts = np.diff(csr.indptr)
    rows = np.nonzero(counts)[0]
    if rows.size:
        out[rows] = np.minimum.reduceat(vals, csr.indptr[rows])
    return np.minimum(out, INF).reshape(weights.shape)


def check_invariants(weights, g, rhs, queued, goal) -> None:  # type: ignore[no-untyped-def]
    """D* Lite invariants: rhs(s) = min succ c + g for s != goal, rhs(goal) = 0, and the open list
    holds exactly the inconsistent cells."""
    exp = expected_rhs(weights, g)
    exp[goal] = 0
    bad = np.argwhere(exp != rhs)
    assert bad.size == 0, (
        f"rhs inconsistent at {bad[:5].tolist()}: {rhs[tuple(bad[0])]} != {exp[tuple(bad[0])]}"
    )
    inconsistent = {(int(r), int(c)) for r, c in np.argwhere(g != rhs)}
    assert inconsistent == set(queued), (
        f"open list != inconsistent cells: missing {sorted(inconsistent - set(queued))[:5]}, "
        f"extra {sorted(set(queued) - inconsistent)[:5]}"
    )


def assert_valid_path(weights: NDArray[np.integer], path: NDArray[np.integer], start, goal) -> None:  # type: ignore[no-untyped-def]
    """Start to goal, 8-connected steps, never in an obstacle, no diagonal past a blocked side cell."""
    assert tuple(path[0]) == tuple(start) and tuple(path[-1]) == tuple(goal)
    for k in range(len(path)):
        assert weights[tuple(path[k])] != BLOCKED, f"path enters obstacle at {tuple(path[k])}"
    steps = np.diff(path, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1), "path has a non-8-connected step"
    for (r, c), (dr, dc) in zip(path[:-1], steps):
        if dr != 0 and dc != 0:
            assert weights[r, c + dc] != BLOCKED and weights[r + dr, c] != BLOCKED, f"corner cut at {(r, c)}"
