"""The label rule for a height-above-ground raster without building footprints or point classes:
which high cells are buildings (and which building), which vegetation.

The rule works on *segments*, not on single cells. The cells at least :data:`BUILDING_MIN_M` high are
cut into segments: 4-connected parts in which neighbouring cells differ by at most :data:`SEGMENT_STEP_M`.
The height step at a building's edge (roof -> ground) is never inside a segment, so a wall cannot make a
roof look rough (the old rule, a 3x3 standard deviation over all cells, called every cell beside a wall
a tree: 57% of Alexandria's high cells). A segment is a roof when it is

* large enough (:data:`ROOF_MIN_M2`): a noisy tree crown breaks into many small segments;
* nearly planar inside (mean absolute second difference of heights along rows and columns within the
  segment below :data:`CURVATURE_MAX_M`): planes and gable roofs have ~0, crowns do not;
* bounded by walls, not slopes: at most :data:`GRADUAL_EDGE_MAX` of its boundary steps down by less
  than :data:`WALL_MIN_M` (a crown's plateau is ringed by gently lower cells, a roof by a wall or by a
  neighbouring roof);
* not a small island in vegetation (below :data:`ISLAND_MAX_M2` with more than :data:`ISLAND_VEG_SHARE`
  of its boundary on vegetation: the flat top of a tree).

Building instances are the connected parts of the building cells in which neighbours differ by at most
:data:`INSTANCE_STEP_M`, so a row of houses whose roofs are at different heights gives one instance
per house (houses of the same height that share walls stay one). Parts below :data:`ROOF_MIN_M2` join
the neighbouring instance they share the most edge with. The other cells at least
:data:`VEGETATION_MIN_M` high are vegetation; the rest ground.

Measured on the Alexandria nDSM (2 m cells) against its 84 footprints (``buildings.geojson``, 6402
cells): 90.3% of the footprint cells are labelled building (the old rule: 80.6%), and 69% of the high
cells outside footprints (buildings without a footprint and trees); see
tests/common/cityio/test_labels.py. Thresholds were tuned on that raster (2 m cells).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from common.cityio import BUILDING, GROUND, VEGETATION

BUILDING_MIN_M = 2.5
"""Cells at least this high above ground may be buildings (the project's long-standing threshold)."""
VEGETATION_MIN_M = 0.5
"""Non-building cells at least this high are vegetation (a bush, a hedge); lower ones ground."""
SEGMENT_STEP_M = 0.75
"""Neighbours in one segment differ by at most this: a 30 degree roof at 1 m cells rises 0.58 m."""
ROOF_MIN_M2 = 24.0
"""A roof segment covers at least this area (6 cells of 2 m): smaller ones are crown fragments."""
CURVATURE_MAX_M = 0.6
"""Mean |h[i-1] + h[i+1] - 2 h[i]| within a roof segment is below this (0 for any plane)."""
WALL_MIN_M = 1.5
"""A boundary step down by at least this (or to a cell below :data:`BUILDING_MIN_M`) is a wall."""
GRADUAL_EDGE_MAX = 0.5
"""A roof segment has at most this share of its boundary stepping down gently (0 < drop < wall)."""
ISLAND_MAX_M2 = 100.0
"""Segments smaller than this that are mostly ringed by vegetation are tree tops."""
ISLAND_VEG_SHARE = 0.5
"""... "mostly": more than this share of the boundary."""
INSTANCE_STEP_M = 0.75
"""Neighbouring building cells differing by more than this belong to different buildings (on Alexandria
1.5 m merged 61 of the 84 footprints into 14 instances, 0.75 m 44)."""

_SIDES = ((0, 1), (0, -1), (1, 0), (-1, 0))


def shifted(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """``out[r, c] = a[r + dy, c + dx]``, ``fill`` outside the array (no wrap-around)."""
    out = np.full_like(a, fill)
    H, W = a.shape
    out[max(0, -dy) : H - max(0, dy), max(0, -dx) : W - max(0, dx)] = a[
        max(0, dy) : H - max(0, -dy), max(0, dx) : W - max(0, -dx)
    ]
    return out


def segments(h: np.ndarray, mask: np.ndarray, step: float) -> np.ndarray:
    """int64 (H, W): 4-connected parts of ``mask`` whose neighbours differ by at most ``step`` metres,
    numbered 1..n (0 outside ``mask``)."""
    H, W = h.shape
    idx = np.arange(H * W).reshape(H, W)
    rows, cols = [], []
    for a, b in (
        ((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
        ((slice(0, -1), slice(None)), (slice(1, None), slice(None))),
    ):
        ok = mask[a] & mask[b] & (np.abs(h[a] - h[b]) <= step)
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = sparse.coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(H * W, H * W))
    _, lab = connected_components(graph, directed=False)
    lab = lab.reshape(H, W) + 1
    lab[~mask] = 0
    return _renumber(lab)


def _renumber(lab: np.ndarray) -> np.ndarray:
    """``lab`` (>= 0) renumbered 0, 1..n with 0 kept for 0."""
    _, dense = np.unique(np.r_[0, lab.ravel()], return_inverse=True)
    return dense[1:].reshape(lab.shape)


def _per_segment(seg: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(seg.ravel(), weights=values.ravel().astype(np.float64), minlength=n + 1)


def roof_segments(h: np.ndarray, res: float) -> tuple[np.ndarray, np.ndarray]:
    """``(seg, is_roof)``: the segments of the high cells of ``h`` (float32 (H, W) metres, no NaN) and a
    bool (n + 1,) saying which are roofs (index 0, the low cells, is False); see the module doc."""
    high = h >= BUILDING_MIN_M
    seg = segments(h, high, SEGMENT_STEP_M)
    n = int(seg.max())
    area = np.bincount(seg.ravel(), minlength=n + 1) * res * res
    curv = np.zeros(h.shape)
    curv_n = np.zeros(h.shape)
    for axis_pair in (((0, 1), (0, -1)), ((1, 0), (-1, 0))):
        (ay, ax), (by, bx) = axis_pair
        ha, hb = shifted(h, ay, ax, np.nan), shifted(h, by, bx, np.nan)
        same = (seg > 0) & (shifted(seg, ay, ax, 0) == seg) & (shifted(seg, by, bx, 0) == seg)
        curv += np.where(same, np.abs(ha + hb - 2 * h), 0.0)
        curv_n += same
    curvature = _per_segment(seg, curv, n) / np.maximum(_per_segment(seg, curv_n, n), 1)
    gentle = np.zeros(n + 1)
    border = np.zeros(n + 1)
    for dy, dx in _SIDES:
        nb_seg = shifted(seg, dy, dx, -1)
        edge = (seg > 0) & (nb_seg != seg)
        drop = h - shifted(h, dy, dx, 0.0)
        nb_high = shifted(high, dy, dx, False)
        gentle += _per_segment(seg, edge & nb_high & (drop > 0) & (drop < WALL_MIN_M), n)
        border += _per_segment(seg, edge, n)
    roof = (
        (area >= ROOF_MIN_M2)
        & (curvature < CURVATURE_MAX_M)
        & (gentle / np.maximum(border, 1) <= GRADUAL_EDGE_MAX)
    )
    roof[0] = False
    veg = high & ~roof[seg]
    on_veg = np.zeros(n + 1)
    for dy, dx in _SIDES:
        edge = (seg > 0) & (shifted(seg, dy, dx, -1) != seg)
        on_veg += _per_segment(seg, edge & shifted(veg, dy, dx, False), n)
    island = (area < ISLAND_MAX_M2) & (on_veg / np.maximum(border, 1) > ISLAND_VEG_SHARE)
    return seg, roof & ~island


def building_instances(h: np.ndarray, building: np.ndarray, res: float) -> np.ndarray:
    """int32 (H, W): building instances 1..n over the ``building`` cells of ``h`` (metres): connected
    parts whose neighbours differ by at most :data:`INSTANCE_STEP_M`, parts below :data:`ROOF_MIN_M2`
    merged into the neighbour they share the most edge with (kept alone if they have none)."""
    inst = segments(np.nan_to_num(h, nan=0.0), building, INSTANCE_STEP_M)
    n = int(inst.max())
    if n == 0:
        return inst.astype(np.int32)
    area = np.bincount(inst.ravel(), minlength=n + 1) * res * res
    small = area < ROOF_MIN_M2
    small[0] = False
    if small.any():
        # edges (small part a, other part b) with counts; each small part joins its most shared neighbour
        pairs = []
        for dy, dx in _SIDES:
            nb = shifted(inst, dy, dx, 0)
            e = small[inst] & (nb > 0) & (nb != inst) & ~small[nb]
            pairs.append(np.stack([inst[e], nb[e]], axis=1))
        p = np.concatenate(pairs)
        target = np.arange(n + 1)
        if len(p):
            uniq, counts = np.unique(p, axis=0, return_counts=True)
            order = np.lexsort((-counts, uniq[:, 0]))
            uniq = uniq[order]
            first = np.r_[True, uniq[1:, 0] != uniq[:-1, 0]]
            target[uniq[first, 0]] = uniq[first, 1]
        inst = target[inst]
        inst = _renumber(inst)
    return inst.astype(np.int32)


def label_heights(hag: np.ndarray, res: float) -> tuple[np.ndarray, np.ndarray]:
    """``(labels, building_id)`` for a height-above-ground raster without footprints or classes.

    Args:
        hag: float (H, W) metres above ground; NaN (no data) counts as ground.
        res: cell side, metres.

    Returns:
        labels uint8 (H, W) (:data:`~common.cityio.GROUND`, ``BUILDING``, ``VEGETATION``) and
        building_id int32 (H, W) (0 outside buildings, instances 1..n); see the module doc.
    """
    h = np.nan_to_num(np.asarray(hag, dtype=np.float64), nan=0.0)
    if h.ndim != 2:
        raise ValueError(f"hag must be 2D, got shape {h.shape}")
    seg, roof = roof_segments(h, float(res))
    building = roof[seg]
    labels = np.full(h.shape, GROUND, dtype=np.uint8)
    labels[(h >= VEGETATION_MIN_M) & ~building] = VEGETATION
    labels[building] = BUILDING
    return labels, building_instances(h, building, float(res))
