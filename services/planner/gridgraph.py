"""The grid graph and open list that the compiled D* Lite (:mod:`services.planner.dstar`) and A*
(:mod:`services.planner.astar`) share: the 8-connected edges and their integer costs, the octile
heuristic, a binary min-heap over integer key pairs, and the ``meta`` scalar slots.

Data layout: see :mod:`services.planner.dstar` (N = H * W cells, cell ``s = r * W + c``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from services.planner.grid import BLOCKED, DIAGONAL, INF, OFFSETS, STRAIGHT, UNIT_WEIGHT

_DR = np.ascontiguousarray(OFFSETS[:, 0])
_DC = np.ascontiguousarray(OFFSETS[:, 1])
_TWO_UNITS = 2 * UNIT_WEIGHT

# meta slots
M_SIZE, M_KM, M_START, M_GOAL, M_EXP, M_H, M_W, M_LAST, M_STAMP = range(9)
META_SIZE = 9


# --------------------------------------------------------------------------- graph
@njit(cache=True)
def octile_units(r0: int, c0: int, r1: int, c1: int) -> int:
    dr = abs(r0 - r1)
    dc = abs(c0 - c1)
    if dr < dc:
        return DIAGONAL * dr + STRAIGHT * (dc - dr)
    return DIAGONAL * dc + STRAIGHT * (dr - dc)


@njit(cache=True)
def edge(w, h, wd, s, r, c, k):  # type: ignore[no-untyped-def]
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
def key_less(a1, a2, b1, b2):  # type: ignore[no-untyped-def]
    return a1 < b1 or (a1 == b1 and a2 < b2)


@njit(cache=True)
def sift_up(hn, hk1, hk2, hpos, i):  # type: ignore[no-untyped-def]
    n = hn[i]
    k1 = hk1[i]
    k2 = hk2[i]
    while i > 0:
        p = (i - 1) >> 1
        if key_less(k1, k2, hk1[p], hk2[p]):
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
def sift_down(hn, hk1, hk2, hpos, i, size):  # type: ignore[no-untyped-def]
    n = hn[i]
    k1 = hk1[i]
    k2 = hk2[i]
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        right = child + 1
        if right < size and key_less(hk1[right], hk2[right], hk1[child], hk2[child]):
            child = right
        if key_less(hk1[child], hk2[child], k1, k2):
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
def heap_set(hn, hk1, hk2, hpos, meta, s, k1, k2):  # type: ignore[no-untyped-def]
    """Insert cell s with key (k1, k2), or change its key if it is queued."""
    i = hpos[s]
    if i < 0:
        i = meta[M_SIZE]
        meta[M_SIZE] = i + 1
        hn[i] = s
        hk1[i] = k1
        hk2[i] = k2
        hpos[s] = i
        sift_up(hn, hk1, hk2, hpos, i)
    else:
        o1 = hk1[i]
        o2 = hk2[i]
        hk1[i] = k1
        hk2[i] = k2
        if key_less(k1, k2, o1, o2):
            sift_up(hn, hk1, hk2, hpos, i)
        else:
            sift_down(hn, hk1, hk2, hpos, i, meta[M_SIZE])


@njit(cache=True)
def heap_remove(hn, hk1, hk2, hpos, meta, s):  # type: ignore[no-untyped-def]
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
    if i > 0 and key_less(hk1[i], hk2[i], hk1[(i - 1) >> 1], hk2[(i - 1) >> 1]):
        sift_up(hn, hk1, hk2, hpos, i)
    else:
        sift_down(hn, hk1, hk2, hpos, i, last)


# --------------------------------------------------------------------------- D* Lite


def as_cell(cell: tuple[int, int], shape: tuple[int, int], name: str) -> tuple[int, int]:
    r, c = int(cell[0]), int(cell[1])
    if not (0 <= r < shape[0] and 0 <= c < shape[1]):
        raise ValueError(f"{name} {tuple(cell)} lies outside the {shape} grid")
    return r, c
