"""Compiled D* Lite and A* on the grid graph of ``grid.py``, sharing one heap, neighbour and cost code.

``DStarLite`` is the optimized D* Lite of Koenig & Likhachev 2002 (Fig. 4), the same algorithm as the
readable ``dstar_ref.DStarLiteRef`` (the tests hold the two to each other and to scipy's Dijkstra).
``AStar`` is a from-scratch A* written with the same numba functions (``_edge``, ``_octile``, the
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

from services.planner.grid import (
    BLOCKED,
    DIAGONAL,
    INF,
    MAX_WEIGHT,
    OFFSETS,
    STRAIGHT,
    UNIT_WEIGHT,
    octile,
    validate_weights,
)

STATUS_OK = "ok"
STATUS_NO_PATH = "no-path"

_DR = np.ascontiguousarray(OFFSETS[:, 0])
_DC = np.ascontiguousarray(OFFSETS[:, 1])
_TWO_UNITS = 2 * UNIT_WEIGHT

# meta slots
M_SIZE, M_KM, M_START, M_GOAL, M_EXP, M_H, M_W, M_LAST, M_STAMP = range(9)
META_SIZE = 9


# --------------------------------------------------------------------------- graph
@njit(cache=True)
def _octile(r0: int, c0: int, r1: int, c1: int) -> int:
    dr = abs(r0 - r1)
    dc = abs(c0 - c1)
    if dr < dc:
        return DIAGONAL * dr + STRAIGHT * (dc - dr)
    return DIAGONAL * dc + STRAIGHT * (dr - dc)


@njit(cache=True)
def _edge(w, h, wd, s, r, c, k):  # type: ignore[no-untyped-def]
    """(neighbour k of cell s = r * wd + c, or -1 outside the grid; cost of the edge or INF).

    The caller passes ``r, c`` with ``s`` so the hot loops divide once per vertex, not once per edge.
    """
    dr = _DR[k]
    dc = _DC[k]
    r1 = r + dr
    c1 = c + dc
    if r1 < 0 or r1 >= h or c1 < 0 or c1 >= wd:
        return -1, INF
    v = r1 * wd + c1
    wu = np.int64(w[s])
    wv = np.int64(w[v])
    if wu == BLOCKED or wv == BLOCKED:
        return v, INF
    if dr != 0 and dc != 0:
        if w[r * wd + c1] == BLOCKED or w[r1 * wd + c] == BLOCKED:
            return v, INF  # no corner cutting
        return v, DIAGONAL * (wu + wv) // _TWO_UNITS
    return v, STRAIGHT * (wu + wv) // _TWO_UNITS


# --------------------------------------------------------------------------- heap
@njit(cache=True)
def _less(a1, a2, b1, b2):  # type: ignore[no-untyped-def]
    return a1 < b1 or (a1 == b1 and a2 < b2)


@njit(cache=True)
def _sift_up(hn, hk1, hk2, hpos, i):  # type: ignore[no-untyped-def]
    n = hn[i]
    k1 = hk1[i]
    k2 = hk2[i]
    while i > 0:
        p = (i - 1) >> 1
        if _less(k1, k2, hk1[p], hk2[p]):
            hn[i] = hn[p]
            hk1[i] = hk1[p]
            hk2[i] = hk2[p]
            hpos[hn[i]] = i
            i = p
        else:
            break
    hn[i] = n
    hk1[i] = k1
    hk2[i] = k2
    hpos[n] = i


@njit(cache=True)
def _sift_down(hn, hk1, hk2, hpos, i, size):  # type: ignore[no-untyped-def]
    n = hn[i]
    k1 = hk1[i]
    k2 = hk2[i]
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        right = child + 1
        if right < size and _less(hk1[right], hk2[right], hk1[child], hk2[child]):
            child = right
        if _less(hk1[child], hk2[child], k1, k2):
            hn[i] = hn[child]
            hk1[i] = hk1[child]
            hk2[i] = hk2[child]
            hpos[hn[i]] = i
            i = child
        else:
            break
    hn[i] = n
    hk1[i] = k1
    hk2[i] = k2
    hpos[n] = i


@njit(cache=True)
def _heap_set(hn, hk1, hk2, hpos, meta, s, k1, k2):  # type: ignore[no-untyped-def]
    """Insert cell s with key (k1, k2), or change its key if it is queued."""
    i = hpos[s]
    if i < 0:
        i = meta[M_SIZE]
        meta[M_SIZE] = i + 1
        hn[i] = s
        hk1[i] = k1
        hk2[i] = k2
        hpos[s] = i
        _sift_up(hn, hk1, hk2, hpos, i)
    else:
        o1 = hk1[i]
        o2 = hk2[i]
        hk1[i] = k1
        hk2[i] = k2
        if _less(k1, k2, o1, o2):
            _sift_up(hn, hk1, hk2, hpos, i)
        else:
            _sift_down(hn, hk1, hk2, hpos, i, meta[M_SIZE])


@njit(cache=True)
def _heap_remove(hn, hk1, hk2, hpos, meta, s):  # type: ignore[no-untyped-def]
    i = hpos[s]
    if i < 0:
        return
    last = meta[M_SIZE] - 1
    meta[M_SIZE] = last
    hpos[s] = -1
    if i == last:
        return
    hn[i] = hn[last]
    hk1[i] = hk1[last]
    hk2[i] = hk2[last]
    hpos[hn[i]] = i
    if i > 0 and _less(hk1[i], hk2[i], hk1[(i - 1) >> 1], hk2[(i - 1) >> 1]):
        _sift_up(hn, hk1, hk2, hpos, i)
    else:
        _sift_down(hn, hk1, hk2, hpos, i, last)


# --------------------------------------------------------------------------- D* Lite
@njit(cache=True)
def _key(g, rhs, s, wd, sr, sc, km):  # type: ignore[no-untyped-def]
    m = min(g[s], rhs[s])
    if m >= INF:
        return INF, INF
    r = s // wd
    return m + _octile(r, s - r * wd, sr, sc) + km, m


@njit(cache=True)
def _update_vertex(g, rhs, hn, hk1, hk2, hpos, meta, s, wd, sr, sc, km):  # type: ignore[no-untyped-def]
    if g[s] != rhs[s]:
        k1, k2 = _key(g, rhs, s, wd, sr, sc, km)
        _heap_set(hn, hk1, hk2, hpos, meta, s, k1, k2)
    elif hpos[s] >= 0:
        _heap_remove(hn, hk1, hk2, hpos, meta, s)


@njit(cache=True)
def _best_succ(w, g, h, wd, s):  # type: ignore[no-untyped-def]
    best = INF
    r = s // wd
    c = s - r * wd
    for k in range(8):
        v, cost = _edge(w, h, wd, s, r, c, k)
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
        if not (_less(t1, t2, s1, s2) or rhs[start] > g[start]):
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
        if _less(t1, t2, n1, n2):
            _heap_set(hn, hk1, hk2, hpos, meta, u, n1, n2)
        elif g[u] > rhs[u]:
            g[u] = rhs[u]
            _heap_remove(hn, hk1, hk2, hpos, meta, u)
            gu = g[u]
            for k in range(8):
                v, cost = _edge(w, h, wd, u, ur, uc, k)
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
                    v, cost = _edge(w, h, wd, u, ur, uc, k)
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
            old[i, k] = _edge(w, h, wd, aff[i], ar, aff[i] - ar * wd, k)[1]
    for i in range(rows.shape[0]):
        w[rows[i] * wd + cols[i]] = new_w[i]
    for i in range(na):
        u = aff[i]
        ur = u // wd
        uc = u - ur * wd
        for k in range(8):
            v, c_new = _edge(w, h, wd, u, ur, uc, k)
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
            v, cost = _edge(w, h, wd, s, r, c, k)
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


# --------------------------------------------------------------------------- A*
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
    h0 = _octile(r, start - r * wd, gr, gc)
    _heap_set(hn, hk1, hk2, hpos, ameta, start, h0, h0)
    cost = INF
    n_exp = 0
    while ameta[M_SIZE] > 0:
        u = hn[0]
        _heap_remove(hn, hk1, hk2, hpos, ameta, u)
        closed[u] = gen
        n_exp += 1
        if u == goal:
            cost = g[u]
            break
        gu = g[u]
        ur = u // wd
        uc = u - ur * wd
        for k in range(8):
            v, c = _edge(w, h, wd, u, ur, uc, k)
            if c >= INF or closed[v] == gen:
                continue
            ng = gu + c
            if seen[v] != gen or ng < g[v]:
                seen[v] = gen
                g[v] = ng
                parent[v] = u
                rv = v // wd
                hv = _octile(rv, v - rv * wd, gr, gc)
                _heap_set(hn, hk1, hk2, hpos, ameta, v, ng + hv, hv)
    for i in range(ameta[M_SIZE]):
        hpos[hn[i]] = -1
    ameta[M_SIZE] = 0
    return cost, n_exp


# --------------------------------------------------------------------------- Python API
def _as_cell(cell: tuple[int, int], shape: tuple[int, int], name: str) -> tuple[int, int]:
    r, c = int(cell[0]), int(cell[1])
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise ValueError(f"{name} {tuple(cell)} lies outside the {shape} grid")
    return r, c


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
        sr, sc = _as_cell(start, self.shape, "start")
        gr, gc = _as_cell(goal, self.shape, "goal")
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
        r, c = _as_cell(new_start, self.shape, "start")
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
        sr, sc = _as_cell(start, self.shape, "start")
        gr, gc = _as_cell(goal, self.shape, "goal")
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
