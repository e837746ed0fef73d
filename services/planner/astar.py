"""A* from scratch on the weight grid, built from the same compiled graph and heap code as the D* Lite
(:mod:`services.planner.gridgraph`), so that a timing ratio between the two measures the algorithm, not
the compiler (``bench/planner.py``, ``tests/planner/test_movingai.py``)."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from services.planner.grid import BLOCKED, INF, validate_weights
from services.planner.gridgraph import M_SIZE, META_SIZE, as_cell, edge, heap_remove, heap_set, octile_units


@njit(cache=True)
def _astar(w, h, wd, start, goal, g, parent, seen, closed, gen, hn, hk1, hk2, hpos, ameta):  # type: ignore[no-untyped-def]
    """A* from scratch, key (f, h): same heap, edges and heuristic as the D* Lite. Returns (cost, expansions).

    ``seen[s] == gen`` marks ``g[s]``/``parent[s]`` as written in this search and ``closed[s] == gen``
    as expanded, so nothing is cleared between searches.
    """
    if w[start] == BLOCKED or w[goal] == BLOCKED:
        return INF, 0
    gr = goal // wd
    gc = goal - gr * wd
    ameta[M_SIZE] = 0
    seen[start] = gen
    g[start] = 0
    parent[start] = -1
    r = start // wd
    h0 = octile_units(r, start - r * wd, gr, gc)
    heap_set(hn, hk1, hk2, hpos, ameta, start, h0, h0)
    cost = INF
    n_exp = 0
    while ameta[M_SIZE] > 0:
        u = hn[0]
        heap_remove(hn, hk1, hk2, hpos, ameta, u)
        closed[u] = gen
        n_exp += 1
        if u == goal:
            cost = g[u]
            break
        gu = g[u]
        ur = u // wd
        uc = u - ur * wd
        for k in range(8):
            v, c = edge(w, h, wd, u, ur, uc, k)
            if c >= INF or closed[v] == gen:
                continue
            ng = gu + c
            if seen[v] != gen or ng < g[v]:
                seen[v] = gen
                g[v] = ng
                parent[v] = u
                rv = v // wd
                hv = octile_units(rv, v - rv * wd, gr, gc)
                heap_set(hn, hk1, hk2, hpos, ameta, v, ng + hv, hv)
    for i in range(ameta[M_SIZE]):
        hpos[hn[i]] = -1
    ameta[M_SIZE] = 0
    return cost, n_exp


class AStar:
    """A* from scratch on a weight grid, built from the same numba code as ``DStarLite``.

    Buffers are allocated once; each ``search`` starts a fresh search (stamps, not clears, reset it).
    """

    def __init__(self, weights: NDArray[np.integer]) -> None:
        w = validate_weights(weights)
        self.shape: tuple[int, int] = (int(w.shape[0]), int(w.shape[1]))
        n = w.size
        self._w = w.ravel().copy()
        self._g = np.zeros(n, dtype=np.int64)
        self._parent = np.full(n, -1, dtype=np.int64)
        self._seen = np.zeros(n, dtype=np.int64)
        self._closed = np.zeros(n, dtype=np.int64)
        self._hn = np.zeros(n, dtype=np.int64)
        self._hk1 = np.zeros(n, dtype=np.int64)
        self._hk2 = np.zeros(n, dtype=np.int64)
        self._hpos = np.full(n, -1, dtype=np.int64)
        self._meta = np.zeros(META_SIZE, dtype=np.int64)
        self._gen = 0
        self.last_expansions = 0
        self._last: tuple[int, int] = (-1, -1)

    def set_weights(self, weights: NDArray[np.integer]) -> None:
        w = validate_weights(weights)
        if w.shape != self.shape:
            raise ValueError(f"weights shape {w.shape} differs from {self.shape}")
        self._w[:] = w.ravel()

    def search(self, start: tuple[int, int], goal: tuple[int, int]) -> int:
        """Plan from scratch; returns the cost in integer units (``INF`` when there is no path)."""
        sr, sc = as_cell(start, self.shape, "start")
        gr, gc = as_cell(goal, self.shape, "goal")
        wd = self.shape[1]
        self._gen += 1
        s, t = sr * wd + sc, gr * wd + gc
        cost, n_exp = _astar(
            self._w, self.shape[0], wd, s, t, self._g, self._parent, self._seen, self._closed,
            self._gen, self._hn, self._hk1, self._hk2, self._hpos, self._meta,
        )  # fmt: skip
        self.last_expansions = int(n_exp)
        self._last = (s, t) if cost < INF else (-1, -1)
        return int(cost)

    def path(self) -> NDArray[np.int64]:
        """Cells ``(K, 2)`` of the last successful search, start first; ``(0, 2)`` otherwise."""
        s, t = self._last
        if s < 0:
            return np.zeros((0, 2), dtype=np.int64)
        cells = [t]
        while cells[-1] != s:
            cells.append(int(self._parent[cells[-1]]))
        flat = np.array(cells[::-1], dtype=np.int64)
        return np.stack(np.divmod(flat, self.shape[1]), axis=1)
