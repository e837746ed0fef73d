"""Reference D* Lite in plain Python: the readable version the compiled one (``dstar.py``) is held to.

This is the optimized D* Lite of Koenig & Likhachev, "D* Lite", AAAI 2002, Fig. 4, on the grid graph
of ``grid.py`` (8-connected, integer octile costs, no corner cutting). The search runs backwards from
the goal: ``g(s)`` and ``rhs(s)`` estimate the cost from ``s`` to the goal, the path cost is
``rhs(start)`` and the path follows the argmin of ``c(s, s') + g(s')`` from the start.

The open list is a binary heap (``heapq``) with lazy deletion: ``self._key`` holds the current key of
every queued vertex, and heap entries whose key no longer matches are dropped when they surface.
Keys are pairs of Python ints, so every comparison is exact (:mod:`services.planner.grid` says why).

It is slow (about 1e5 expansions per second) and meant for tests on small grids.
"""

from __future__ import annotations

import heapq

import numpy as np
from numpy.typing import NDArray

from services.planner.grid import BLOCKED, INF, OFFSETS, edge_cost, octile, validate_weights

Cell = tuple[int, int]
Key = tuple[int, int]

STATUS_OK = "ok"
STATUS_NO_PATH = "no-path"


class DStarLiteRef:
    """D* Lite on a weight grid (``int (H, W)``, 0 = blocked, >= 1000 = per-mille cost multiplier).

    ``start`` and ``goal`` are ``(row, col)`` cells. Call ``plan()``, then ``path()``; after the map
    changes call ``update_cells`` and after the drone moves ``move_start``, then ``plan()`` again.
    """

    def __init__(self, weights: NDArray[np.integer], start: Cell, goal: Cell) -> None:
        self.weights = validate_weights(weights).copy()
        self.shape = self.weights.shape
        self.start = self._check_cell(start, "start")
        self.goal = self._check_cell(goal, "goal")
        self.last = self.start
        self.km = 0
        self.g: dict[Cell, int] = {}
        self.rhs: dict[Cell, int] = {self.goal: 0}
        self._heap: list[tuple[Key, Cell]] = []
        self._key: dict[Cell, Key] = {}
        self.expansions = 0
        self._push(self.goal, self.calculate_key(self.goal))

    # ----------------------------------------------------------------- helpers
    def _check_cell(self, cell: Cell, name: str) -> Cell:
        r, c = int(cell[0]), int(cell[1])
        if not (0 <= r < self.shape[0] and 0 <= c < self.shape[1]):
            raise ValueError(f"{name} {cell} lies outside the {self.shape} grid")
        return (r, c)

    def g_of(self, s: Cell) -> int:
        return self.g.get(s, INF)

    def rhs_of(self, s: Cell) -> int:
        return self.rhs.get(s, INF)

    def neighbours(self, s: Cell) -> list[tuple[Cell, int]]:
        """The 8-neighbours of ``s`` joined to it by an edge, with the edge cost (Succ = Pred here)."""
        out = []
        for dr, dc in OFFSETS:
            cost = edge_cost(self.weights, s[0], s[1], int(dr), int(dc))
            if cost < INF:
                out.append(((s[0] + int(dr), s[1] + int(dc)), cost))
        return out

    def calculate_key(self, s: Cell) -> Key:
        m = min(self.g_of(s), self.rhs_of(s))
        if m >= INF:
            return (INF, INF)
        return (m + octile(*self.start, *s) + self.km, m)

    def _push(self, s: Cell, key: Key) -> None:
        self._key[s] = key
        heapq.heappush(self._heap, (key, s))

    def _top(self) -> tuple[Key, Cell | None]:
        while self._heap:
            key, s = self._heap[0]
            if self._key.get(s) == key:
                return key, s
            heapq.heappop(self._heap)  # stale entry
        return (INF, INF), None

    def best_succ_cost(self, s: Cell) -> int:
        """min over successors s' of c(s, s') + g(s'): the value rhs(s) must hold."""
        best = INF
        for v, cost in self.neighbours(s):
            gv = self.g_of(v)
            if gv < INF and cost + gv < best:
                best = cost + gv
        return best

    def update_vertex(self, u: Cell) -> None:
        inconsistent = self.g_of(u) != self.rhs_of(u)
        queued = u in self._key
        if inconsistent:
            self._push(u, self.calculate_key(u))  # insert, or update (the old entry turns stale)
        elif queued:
            del self._key[u]

    # ----------------------------------------------------------------- algorithm
    def compute_shortest_path(self) -> None:
        """ComputeShortestPath of Fig. 4."""
        while True:
            k_old, u = self._top()
            start_key = self.calculate_key(self.start)
            if not (k_old < start_key or self.rhs_of(self.start) > self.g_of(self.start)):
                return
            assert u is not None  # an empty queue has key (INF, INF), which is never < a key
            k_new = self.calculate_key(u)
            self.expansions += 1
            if k_old < k_new:
                self._push(u, k_new)
            elif self.g_of(u) > self.rhs_of(u):
                self.g[u] = self.rhs_of(u)
                del self._key[u]
                gu = self.g[u]
                for s, cost in self.neighbours(u):
                    if s != self.goal and cost + gu < self.rhs_of(s):
                        self.rhs[s] = cost + gu
                    self.update_vertex(s)
            else:
                g_old = self.g_of(u)
                self.g[u] = INF
                for s, cost in [*self.neighbours(u), (u, 0)]:
                    if self.rhs_of(s) == cost + g_old and s != self.goal:
                        self.rhs[s] = self.best_succ_cost(s)
                    self.update_vertex(s)

    def plan(self) -> str:
        """Bring the search up to date for the current start; returns the status."""
        if self.weights[self.start] == BLOCKED or self.weights[self.goal] == BLOCKED:
            return STATUS_NO_PATH
        self.compute_shortest_path()
        return self.status

    @property
    def status(self) -> str:
        if self.weights[self.start] == BLOCKED or self.weights[self.goal] == BLOCKED:
            return STATUS_NO_PATH
        return STATUS_OK if self.rhs_of(self.start) < INF else STATUS_NO_PATH

    @property
    def cost(self) -> int:
        """Path cost in integer units (``INF`` when there is no path); valid after ``plan()``."""
        return INF if self.status == STATUS_NO_PATH else self.rhs_of(self.start)

    def move_start(self, new_start: Cell) -> None:
        """The drone is now at ``new_start``: km += h(s_last, s_start) (keys stay lower bounds)."""
        new_start = self._check_cell(new_start, "start")
        self.km += octile(*self.last, *new_start)
        self.last = new_start
        self.start = new_start

    def update_cells(
        self, rows: NDArray[np.integer], cols: NDArray[np.integer], new: NDArray[np.integer]
    ) -> None:
        """Set new weights for some cells and repair rhs for every edge whose cost changed (Fig. 4)."""
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        new = np.asarray(new).ravel()
        h, w = self.shape
        affected: set[Cell] = set()
        for r, c in zip(rows.tolist(), cols.tolist()):
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    if 0 <= r + dr < h and 0 <= c + dc < w:
                        affected.add((r + dr, c + dc))
        # An edge's cost depends on its two ends and (diagonal) its two side cells, all in the 3x3
        # block around any changed cell: so every changed edge has both ends in `affected`.
        old = {u: {v: cost for v, cost in self._all_edges(u)} for u in affected}
        updated = validate_weights(self._with(rows, cols, new))
        self.weights = updated
        for u in sorted(affected):
            for v, c_new in self._all_edges(u):
                c_old = old[u][v]
                if c_old == c_new:
                    continue
                gv = self.g_of(v)
                if c_old > c_new:
                    if u != self.goal and gv < INF and c_new + gv < self.rhs_of(u):
                        self.rhs[u] = c_new + gv
                elif u != self.goal and gv < INF and self.rhs_of(u) == c_old + gv:
                    self.rhs[u] = self.best_succ_cost(u)
                self.update_vertex(u)

    def _with(
        self, rows: NDArray[np.int64], cols: NDArray[np.int64], new: NDArray[np.integer]
    ) -> NDArray[np.int32]:
        out = self.weights.copy()
        out[rows, cols] = new
        return out

    def _all_edges(self, u: Cell) -> list[tuple[Cell, int]]:
        """Every in-grid 8-neighbour of ``u`` with the edge cost, ``INF`` included."""
        h, w = self.shape
        out = []
        for dr, dc in OFFSETS:
            v = (u[0] + int(dr), u[1] + int(dc))
            if 0 <= v[0] < h and 0 <= v[1] < w:
                out.append((v, edge_cost(self.weights, u[0], u[1], int(dr), int(dc))))
        return out

    def path(self) -> NDArray[np.int64]:
        """Cells ``(K, 2)`` from start to goal by argmin of c + g; empty ``(0, 2)`` when there is no path."""
        if self.status != STATUS_OK:
            return np.zeros((0, 2), dtype=np.int64)
        cells = [self.start]
        s = self.start
        limit = self.shape[0] * self.shape[1]
        while s != self.goal:
            best, nxt = INF, None
            for v, cost in self.neighbours(s):
                gv = self.g_of(v)
                if gv < INF and cost + gv < best:
                    best, nxt = cost + gv, v
            if nxt is None or len(cells) > limit:
                return np.zeros((0, 2), dtype=np.int64)
            cells.append(nxt)
            s = nxt
        return np.array(cells, dtype=np.int64)

    # ----------------------------------------------------------------- test support
    def queued(self) -> dict[Cell, Key]:
        """The vertices in the open list with their keys."""
        return dict(self._key)
