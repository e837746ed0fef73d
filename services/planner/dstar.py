"""Compiled D* Lite and A* on the grid graph of ``grid.py``, sharing one heap, neighbour and cost code.

``DStarLite`` is the optimized D* Lite of Koenig & Likhachev 2002 (Fig. 4), the same algorithm as the
readable ``dstar_ref.DStarLiteRef`` (the tests hold the two to each other and to scipy's Dijkstra).
``AStar`` is a from-scratch A* written with the same numba functions (``edge``, ``octile_units``, the
heap), so that a timing ratio between the two measures the algorithm, not the compiler.

Data layout (N = H * W cells, cell ``s = r * W + c``):

- ``w``: int32 (N,) weights (0 = blocked, >= 1000 per-mille multiplier, see ``grid.py``).
- ``g``, ``rhs``: int64 (N,) in integer cost units; ``INF`` = unknown/infinite.
- The open list: a binary min-heap over key pairs ``(k1, k2)`` compared lexicographically, stored as
  ``hn`` (cell at each heap slot, int64 (N,)), ``hk1``/``hk2`` (its key), ``hpos`` (heap slot of each
  cell or -1), so that insert, update (decrease or increase key) and remove are O(log n).
- ``meta``: int64 (META_SIZE,) scalars: heap size, km, start, goal, expansions, H, W, last start, stamp.

All keys are integers: comparisons are exact, which avoids the floating-point trap of float keys
(a replan that stops early with a wrong cost; :mod:`services.planner.grid`).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from services.planner.astar import AStar
from services.planner.grid import BLOCKED, INF, MAX_WEIGHT, STRAIGHT, UNIT_WEIGHT, octile, validate_weights
from services.planner.gridgraph import (
    M_EXP,
    M_GOAL,
    M_H,
    M_KM,
    M_LAST,
    M_SIZE,
    M_STAMP,
    M_START,
    M_W,
    META_SIZE,
    as_cell,
    edge,
    heap_remove,
    heap_set,
    key_less,
    octile_units,
)

STATUS_OK = "ok"
STATUS_NO_PATH = "no-path"

__all__ = ["STATUS_NO_PATH", "STATUS_OK", "AStar", "DStarLite", "warm_up"]


@njit(cache=True)
def _key(g, rhs, s, wd, sr, sc, km):  # type: ignore[no-untyped-def]
    m = min(g[s], rhs[s])
    if m >= INF:
        return INF, INF
    r = s // wd
    return m + octile_units(r, s - r * wd, sr, sc) + km, m


@njit(cache=True)
def _update_vertex(g, rhs, hn, hk1, hk2, hpos, meta, s, wd, sr, sc, km):  # type: ignore[no-untyped-def]
    if g[s] != rhs[s]:
        k1, k2 = _key(g, rhs, s, wd, sr, sc, km)
        heap_set(hn, hk1, hk2, hpos, meta, s, k1, k2)
    elif hpos[s] >= 0:
        heap_remove(hn, hk1, hk2, hpos, meta, s)


@njit(cache=True)
def _best_succ(w, g, h, wd, s):  # type: ignore[no-untyped-def]
    best = INF
    r = s // wd
    c = s - r * wd
    for k in range(8):
        v, cost = edge(w, h, wd, s, r, c, k)
        if cost < INF:
            gv = g[v]
            if gv < INF and cost + gv < best:
                best = cost + gv
    return best


@njit(cache=True)
def _compute_shortest_path(w, g, rhs, hn, hk1, hk2, hpos, meta):  # type: ignore[no-untyped-def]
    """ComputeShortestPath of Fig. 4. Returns the expansions, or -1 if the safety limit tripped."""
    h = meta[M_H]
    wd = meta[M_W]
    start = meta[M_START]
    goal = meta[M_GOAL]
    km = meta[M_KM]
    sr = start // wd
    sc = start - sr * wd
    limit = 8 * h * wd + 64  # a vertex is expanded at most twice per call, plus key refreshes
    n_exp = 0
    while True:
        if meta[M_SIZE] > 0:
            t1 = hk1[0]
            t2 = hk2[0]
        else:
            t1 = INF
            t2 = INF
        s1, s2 = _key(g, rhs, start, wd, sr, sc, km)
        if not (key_less(t1, t2, s1, s2) or rhs[start] > g[start]):
            break
        if meta[M_SIZE] == 0:
            break  # unreachable while the invariants hold: an inconsistent start is queued
        n_exp += 1
        if n_exp > limit:
            meta[M_EXP] += n_exp
            return -1
        u = hn[0]
        ur = u // wd
        uc = u - ur * wd
        n1, n2 = _key(g, rhs, u, wd, sr, sc, km)
        if key_less(t1, t2, n1, n2):
            heap_set(hn, hk1, hk2, hpos, meta, u, n1, n2)
        elif g[u] > rhs[u]:
            g[u] = rhs[u]
            heap_remove(hn, hk1, hk2, hpos, meta, u)
            gu = g[u]
            for k in range(8):
                v, cost = edge(w, h, wd, u, ur, uc, k)
                if cost >= INF:
                    continue
                # Fig. 4 calls UpdateVertex on every predecessor; one whose rhs did not change keeps
                # its status and a stored key that is still a lower bound, so it is skipped.
                if v != goal and cost + gu < rhs[v]:
                    rhs[v] = cost + gu
                    _update_vertex(g, rhs, hn, hk1, hk2, hpos, meta, v, wd, sr, sc, km)
        else:
            g_old = g[u]
            g[u] = INF
            for k in range(9):
                if k < 8:
                    v, cost = edge(w, h, wd, u, ur, uc, k)
                    if cost >= INF:
                        continue
                else:
                    v = u
                    cost = 0
                if v != goal and rhs[v] == cost + g_old:
                    rhs[v] = _best_succ(w, g, h, wd, v)
                    _update_vertex(g, rhs, hn, hk1, hk2, hpos, meta, v, wd, sr, sc, km)
                elif v == u:
                    _update_vertex(g, rhs, hn, hk1, hk2, hpos, meta, v, wd, sr, sc, km)
    meta[M_EXP] += n_exp
    return n_exp


@njit(cache=True)
def _update_cells(w, g, rhs, hn, hk1, hk2, hpos, meta, mark, rows, cols, new_w):  # type: ignore[no-untyped-def]
    """Write new weights and repair rhs for every edge whose cost changed (Fig. 4, main loop)."""
    h = meta[M_H]
    wd = meta[M_W]
    goal = meta[M_GOAL]
    start = meta[M_START]
    sr = start // wd
    sc = start - sr * wd
    km = meta[M_KM]
    stamp = meta[M_STAMP] + 1
    meta[M_STAMP] = stamp
    # Every edge whose cost depends on a changed cell has both ends in the 3x3 block around it.
    aff = np.empty(9 * rows.shape[0], dtype=np.int64)
    na = 0
    for i in range(rows.shape[0]):
        r = rows[i]
        c = cols[i]
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                rr = r + dr
                cc = c + dc
                if 0 <= rr < h and 0 <= cc < wd:
                    v = rr * wd + cc
                    if mark[v] != stamp:
                        mark[v] = stamp
                        aff[na] = v
                        na += 1
    old = np.empty((na, 8), dtype=np.int64)
    for i in range(na):
        ar = aff[i] // wd
        for k in range(8):
            old[i, k] = edge(w, h, wd, aff[i], ar, aff[i] - ar * wd, k)[1]
    for i in range(rows.shape[0]):
        w[rows[i] * wd + cols[i]] = new_w[i]
    for i in range(na):
        u = aff[i]
        ur = u // wd
        uc = u - ur * wd
        for k in range(8):
            v, c_new = edge(w, h, wd, u, ur, uc, k)
            c_old = old[i, k]
            if c_old == c_new:
                continue
            gv = g[v]
            if c_old > c_new:
                if u != goal and gv < INF and c_new + gv < rhs[u]:
                    rhs[u] = c_new + gv
            elif u != goal and gv < INF and rhs[u] == c_old + gv:
                rhs[u] = _best_succ(w, g, h, wd, u)
            _update_vertex(g, rhs, hn, hk1, hk2, hpos, meta, u, wd, sr, sc, km)
    return na


@njit(cache=True)
def _update_region(w, g, rhs, hn, hk1, hk2, hpos, meta, mark, r0, c0, block):  # type: ignore[no-untyped-def]
    """``_update_cells`` for the cells of ``block`` (h, w) at ``(r0, c0)`` whose weight differs."""
    wd = meta[M_W]
    bh, bw = block.shape
    n = 0
    rows = np.empty(bh * bw, dtype=np.int64)
    cols = np.empty(bh * bw, dtype=np.int64)
    vals = np.empty(bh * bw, dtype=np.int32)
    for i in range(bh):
        for j in range(bw):
            if w[(r0 + i) * wd + c0 + j] != block[i, j]:
                rows[n] = r0 + i
                cols[n] = c0 + j
                vals[n] = block[i, j]
                n += 1
    if n > 0:
        _update_cells(w, g, rhs, hn, hk1, hk2, hpos, meta, mark, rows[:n], cols[:n], vals[:n])
    return n


@njit(cache=True)
def _extract_path(w, g, meta, out):  # type: ignore[no-untyped-def]
    """Follow argmin c(s, s') + g(s') from the start; returns the number of cells, or -1."""
    h = meta[M_H]
    wd = meta[M_W]
    s = meta[M_START]
    goal = meta[M_GOAL]
    out[0] = s
    n = 1
    while s != goal:
        best = INF
        nxt = -1
        r = s // wd
        c = s - r * wd
        for k in range(8):
            v, cost = edge(w, h, wd, s, r, c, k)
            if cost < INF:
                gv = g[v]
                if gv < INF and cost + gv < best:
                    best = cost + gv
                    nxt = v
        if nxt < 0 or n >= out.shape[0]:
            return -1
        out[n] = nxt
        n += 1
        s = nxt
    return n


@njit(cache=True)
def _refresh_key_of(g, rhs, hn, hk1, hk2, hpos, meta, s):  # type: ignore[no-untyped-def]
    wd = meta[M_W]
    start = meta[M_START]
    sr = start // wd
    _update_vertex(g, rhs, hn, hk1, hk2, hpos, meta, s, wd, sr, start - sr * wd, meta[M_KM])


# --------------------------------------------------------------------------- Python API
class DStarLite:
    """Incremental D* Lite on a weight grid (``int (H, W)``, 0 = blocked, >= 1000 per-mille multiplier).

    ``start`` and ``goal`` are ``(row, col)`` cells. ``plan()`` brings the search up to date and returns
    the status (``"ok"`` or ``"no-path"``); ``path()`` gives the cells ``(K, 2)``; ``cost`` is the path
    cost in integer units (``grid.STRAIGHT`` per free side move, ``INF`` without a path) and
    ``cost_cells`` the same in cells. After the map changes call ``update_cells`` or ``update_region``,
    after the drone moves call ``move_start``; ``plan()`` then repairs the previous search.
    A start or goal in an obstacle, or no path at all, gives status ``"no-path"``, never an exception.
    """

    def __init__(self, weights: NDArray[np.integer], start: tuple[int, int], goal: tuple[int, int]) -> None:
        w = validate_weights(weights)
        self.shape: tuple[int, int] = (int(w.shape[0]), int(w.shape[1]))
        h, wd = self.shape
        n = h * wd
        sr, sc = as_cell(start, self.shape, "start")
        gr, gc = as_cell(goal, self.shape, "goal")
        self._w = w.ravel().copy()
        self._g = np.full(n, INF, dtype=np.int64)
        self._rhs = np.full(n, INF, dtype=np.int64)
        self._hn = np.zeros(n, dtype=np.int64)
        self._hk1 = np.zeros(n, dtype=np.int64)
        self._hk2 = np.zeros(n, dtype=np.int64)
        self._hpos = np.full(n, -1, dtype=np.int64)
        self._mark = np.zeros(n, dtype=np.int64)
        self._path_buf = np.zeros(n, dtype=np.int64)
        self._meta = np.zeros(META_SIZE, dtype=np.int64)
        m = self._meta
        m[M_H], m[M_W] = h, wd
        m[M_START] = m[M_LAST] = sr * wd + sc
        m[M_GOAL] = gr * wd + gc
        goal_s = int(m[M_GOAL])
        self._rhs[goal_s] = 0
        _refresh_key_of(self._g, self._rhs, self._hn, self._hk1, self._hk2, self._hpos, m, goal_s)
        self.last_expansions = 0
        self._planned = False

    # ------------------------------------------------------------- state
    def _cell(self, s: int) -> tuple[int, int]:
        return divmod(int(s), self.shape[1])

    @property
    def start(self) -> tuple[int, int]:
        return self._cell(self._meta[M_START])

    @property
    def goal(self) -> tuple[int, int]:
        return self._cell(self._meta[M_GOAL])

    @property
    def weights(self) -> NDArray[np.int32]:
        """The current weight grid ``int32 (H, W)`` (a read-only view)."""
        view = self._w.reshape(self.shape)
        view.flags.writeable = False
        return view

    @property
    def g(self) -> NDArray[np.int64]:
        return self._g.reshape(self.shape)

    @property
    def rhs(self) -> NDArray[np.int64]:
        return self._rhs.reshape(self.shape)

    @property
    def km(self) -> int:
        return int(self._meta[M_KM])

    @property
    def expansions(self) -> int:
        """Total vertex expansions since construction."""
        return int(self._meta[M_EXP])

    def queued(self) -> dict[tuple[int, int], tuple[int, int]]:
        """The vertices in the open list with their stored keys (for tests)."""
        size = int(self._meta[M_SIZE])
        return {self._cell(self._hn[i]): (int(self._hk1[i]), int(self._hk2[i])) for i in range(size)}

    def _endpoint_blocked(self) -> bool:
        return bool(self._w[self._meta[M_START]] == BLOCKED or self._w[self._meta[M_GOAL]] == BLOCKED)

    # ------------------------------------------------------------- algorithm
    def plan(self) -> str:
        """Run ComputeShortestPath for the current start and map; returns the status."""
        if self._endpoint_blocked():
            self.last_expansions = 0
            return STATUS_NO_PATH
        n = _compute_shortest_path(
            self._w, self._g, self._rhs, self._hn, self._hk1, self._hk2, self._hpos, self._meta
        )
        if n < 0:
            raise RuntimeError("D* Lite exceeded its expansion limit: the search invariants are broken")
        self.last_expansions = int(n)
        self._planned = True
        return self.status

    @property
    def status(self) -> str:
        if self._endpoint_blocked():
            return STATUS_NO_PATH
        return STATUS_OK if self._rhs[self._meta[M_START]] < INF else STATUS_NO_PATH

    @property
    def cost(self) -> int:
        """Path cost in integer units, ``INF`` when there is no path (valid after ``plan()``)."""
        return INF if self.status != STATUS_OK else int(self._rhs[self._meta[M_START]])

    @property
    def cost_cells(self) -> float:
        """Path cost in cells (free side move = 1, diagonal = sqrt 2); ``inf`` when there is no path."""
        c = self.cost
        return float("inf") if c >= INF else c / STRAIGHT

    def move_start(self, new_start: tuple[int, int]) -> None:
        """The drone is now at ``new_start``: ``km += h(s_last, s_start)`` keeps stored keys lower bounds."""
        r, c = as_cell(new_start, self.shape, "start")
        wd = self.shape[1]
        lr, lc = self._cell(self._meta[M_LAST])
        self._meta[M_KM] += octile(lr, lc, r, c)
        self._meta[M_START] = self._meta[M_LAST] = r * wd + c
        self._planned = False

    def update_cells(
        self, rows: NDArray[np.integer], cols: NDArray[np.integer], new_weights: NDArray[np.integer]
    ) -> int:
        """Give cells new weights (0 = blocked, >= 1000); returns the number of cells that changed."""
        rows_a = np.asarray(rows, dtype=np.int64).ravel()
        cols_a = np.asarray(cols, dtype=np.int64).ravel()
        new_a = np.asarray(new_weights).ravel()
        if not (rows_a.shape == cols_a.shape == new_a.shape):
            raise ValueError(
                f"rows, cols and weights differ in length: {rows_a.shape}, {cols_a.shape}, {new_a.shape}"
            )
        if rows_a.size == 0:
            return 0
        h, wd = self.shape
        if rows_a.min() < 0 or rows_a.max() >= h or cols_a.min() < 0 or cols_a.max() >= wd:
            raise ValueError(f"cells outside the {self.shape} grid")
        new_a = validate_weights(new_a.reshape(1, -1)).ravel()
        flat = rows_a * wd + cols_a
        if np.unique(flat).size != flat.size:  # a cell given twice: the last value wins
            _, last = np.unique(flat[::-1], return_index=True)
            keep = flat.size - 1 - last
            rows_a, cols_a, new_a, flat = rows_a[keep], cols_a[keep], new_a[keep], flat[keep]
        changed = self._w[flat] != new_a
        if not changed.any():
            return 0
        _update_cells(
            self._w, self._g, self._rhs, self._hn, self._hk1, self._hk2, self._hpos, self._meta,
            self._mark, rows_a[changed], cols_a[changed], new_a[changed],
        )  # fmt: skip
        self._planned = False
        return int(changed.sum())

    def update_region(self, r0: int, c0: int, block: NDArray[np.integer]) -> int:
        """Overwrite the weights of the window whose top-left cell is ``(r0, c0)`` with ``block`` (h, w)."""
        blk = np.asarray(block)
        if blk.ndim != 2:
            raise ValueError(f"block must be 2D, got shape {blk.shape}")
        bh, bw = blk.shape
        h, wd = self.shape
        if r0 < 0 or c0 < 0 or r0 + bh > h or c0 + bw > wd:
            raise ValueError(f"block {blk.shape} at ({r0}, {c0}) does not fit the {self.shape} grid")
        if not np.issubdtype(blk.dtype, np.integer):
            raise ValueError(f"block must hold integer weights, got {blk.dtype}")
        if blk.size and (((blk != BLOCKED) & (blk < UNIT_WEIGHT)).any() or blk.max() > MAX_WEIGHT):
            validate_weights(blk)  # raises with the offending cell
        n = _update_region(
            self._w, self._g, self._rhs, self._hn, self._hk1, self._hk2, self._hpos, self._meta,
            self._mark, int(r0), int(c0), np.ascontiguousarray(blk, dtype=np.int32),
        )  # fmt: skip
        if n:
            self._planned = False
        return int(n)

    def path(self) -> NDArray[np.int64]:
        """Cells ``int64 (K, 2)`` (row, col) from start to goal; ``(0, 2)`` when there is no path."""
        if not self._planned:
            self.plan()
        if self.status != STATUS_OK:
            return np.zeros((0, 2), dtype=np.int64)
        n = _extract_path(self._w, self._g, self._meta, self._path_buf)
        if n < 0:
            return np.zeros((0, 2), dtype=np.int64)
        flat = self._path_buf[:n]
        return np.stack(np.divmod(flat, self.shape[1]), axis=1)


def warm_up() -> None:
    """Run every compiled function once on a tiny grid, so numba's compile (or cache load) happens now."""
    grid = np.full((8, 8), UNIT_WEIGHT, dtype=np.int32)
    d = DStarLite(grid, (0, 0), (7, 7))
    d.plan()
    d.update_cells(np.array([3]), np.array([3]), np.array([BLOCKED]))
    d.update_region(4, 4, np.zeros((2, 2), dtype=np.int32))
    d.move_start((1, 1))
    d.plan()
    d.path()
    a = AStar(grid)
    a.search((0, 0), (7, 7))
    a.path()
