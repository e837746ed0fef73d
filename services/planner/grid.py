"""The planning graph: an 8-connected grid with integer octile costs and no corner cutting.

Every planner in this package (the pure-Python reference D* Lite, the numba D* Lite, the numba A*)
and the test oracle (scipy's ``csgraph.dijkstra``) use this one definition of the graph.

Cells carry an integer *weight* (``int32 (H, W)``):

- ``BLOCKED`` (0): an obstacle; no edge enters or leaves it.
- ``UNIT_WEIGHT`` (1000) or more: traversable. The weight is a per-mille cost multiplier: an unknown
  cell at twice the cost of a free one has weight 2000.

The edge between two 8-neighbours ``u`` and ``v`` costs ``base * (w[u] + w[v]) // (2 * UNIT_WEIGHT)``
with ``base = STRAIGHT`` (1,000,000) for a side move and ``DIAGONAL`` (1,414,214, sqrt(2) rounded up)
for a diagonal one; a diagonal move also needs both side cells traversable (no corner cutting). Costs
are symmetric, so predecessors and successors are the same cells.

Why integers: with float keys and the octile heuristic a stored key can end one
rounding unit above its true value after a replan and D* Lite stops early with a wrong cost. Integer
costs make every key comparison exact. Dividing a cost by ``STRAIGHT`` gives it in cells.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import sparse

STRAIGHT = 1_000_000
"""Cost of a side move between two cells of weight ``UNIT_WEIGHT``."""
DIAGONAL = 1_414_214
"""Cost of a diagonal move: sqrt(2) * STRAIGHT rounded up, so the octile heuristic stays admissible."""
UNIT_WEIGHT = 1000
"""Weight of a free cell; weights are per-mille multipliers of the edge cost."""
BLOCKED = 0
"""Weight of an obstacle cell."""
MAX_WEIGHT = 1_000_000
"""Largest weight accepted (1000x a free cell), which keeps every sum far from overflow."""
INF = 1 << 60
"""Infinite cost. Far above any real path cost (2**24 cells x DIAGONAL x the 1000x weight cap < 2**55)."""

# The 8 neighbour offsets (drow, dcol) and their base costs. Index k and 7 - k are opposite moves.
OFFSETS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], dtype=np.int64)
BASE_COSTS = np.array([DIAGONAL if dr != 0 and dc != 0 else STRAIGHT for dr, dc in OFFSETS], dtype=np.int64)


def octile(r0: int, c0: int, r1: int, c1: int) -> int:
    """Octile distance between two cells in integer cost units (consistent for weights >= 1000)."""
    dr = abs(r0 - r1)
    dc = abs(c0 - c1)
    lo, hi = (dr, dc) if dr < dc else (dc, dr)
    return DIAGONAL * lo + STRAIGHT * (hi - lo)


def edge_cost(weights: NDArray[np.integer], r: int, c: int, dr: int, dc: int) -> int:
    """Cost of the move from cell ``(r, c)`` by ``(dr, dc)`` (one of the 8 offsets), or ``INF``."""
    h, w = weights.shape
    r1, c1 = r + dr, c + dc
    if not (0 <= r1 < h and 0 <= c1 < w):
        return INF
    wu = int(weights[r, c])
    wv = int(weights[r1, c1])
    if wu == BLOCKED or wv == BLOCKED:
        return INF
    if dr != 0 and dc != 0:
        if weights[r, c1] == BLOCKED or weights[r1, c] == BLOCKED:
            return INF
        return DIAGONAL * (wu + wv) // (2 * UNIT_WEIGHT)
    return STRAIGHT * (wu + wv) // (2 * UNIT_WEIGHT)


def validate_weights(weights: NDArray[np.integer]) -> NDArray[np.int32]:
    """Check a weight grid (``int (H, W)``, each 0 or >= ``UNIT_WEIGHT``); return it as contiguous int32."""
    arr = np.asarray(weights)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"weights must be a non-empty 2D grid, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(
            f"weights must be integers (0 = blocked, >= {UNIT_WEIGHT} = traversable), got {arr.dtype}"
        )
    bad = (arr != BLOCKED) & (arr < UNIT_WEIGHT)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(
            f"weight {arr[r, c]} at cell ({r}, {c}): must be {BLOCKED} (blocked) or >= {UNIT_WEIGHT} "
            "(the heuristic is only admissible when no edge is cheaper than a free one)"
        )
    if arr.max(initial=0) > MAX_WEIGHT:
        raise ValueError(f"weights above {MAX_WEIGHT} (1000x a free cell) risk overflow and are refused")
    return np.ascontiguousarray(arr, dtype=np.int32)


def to_csgraph(weights: NDArray[np.integer]) -> sparse.csr_matrix:
    """The same graph as a scipy sparse matrix (``N x N``, ``N = H * W``, node ``r * W + c``), integer costs.

    Used as the oracle: ``scipy.sparse.csgraph.dijkstra(to_csgraph(w), indices=goal)`` gives the exact
    cost from every cell to the goal (costs are symmetric, and below 2**53 so float64 holds them exactly).
    """
    wts = np.asarray(weights).astype(np.int64)
    h, w = wts.shape
    free = wts != BLOCKED
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    vals: list[NDArray[np.int64]] = []
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    for (dr, dc), base in zip(OFFSETS, BASE_COSTS):
        # Source cells (r, c) whose neighbour (r + dr, c + dc) lies inside the grid.
        r0, r1 = max(0, -dr), h - max(0, dr)
        c0, c1 = max(0, -dc), w - max(0, dc)
        if r1 <= r0 or c1 <= c0:
            continue
        src = (slice(r0, r1), slice(c0, c1))
        dst = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
        ok = free[src] & free[dst]
        if dr != 0 and dc != 0:
            ok &= free[r0:r1, c0 + dc : c1 + dc] & free[r0 + dr : r1 + dr, c0:c1]
        cost = base * (wts[src] + wts[dst]) // (2 * UNIT_WEIGHT)
        rows.append(idx[src][ok])
        cols.append(idx[dst][ok])
        vals.append(cost[ok])
    n = h * w
    return sparse.csr_matrix(
        (np.concatenate(vals).astype(np.float64), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )


def path_cost(weights: NDArray[np.integer], path: NDArray[np.integer]) -> int:
    """Sum of the edge costs along a path (``int (K, 2)`` rows, cols); ``INF`` if any step is not an edge."""
    total = 0
    for k in range(len(path) - 1):
        r, c = int(path[k, 0]), int(path[k, 1])
        dr, dc = int(path[k + 1, 0]) - r, int(path[k + 1, 1]) - c
        if max(abs(dr), abs(dc)) != 1:
            return INF
        cost = edge_cost(weights, r, c, dr, dc)
        if cost >= INF:
            return INF
        total += cost
    return total
