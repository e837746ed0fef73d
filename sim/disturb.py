"""The paper's map disturbances: turn a true height map into a rough prior with a target share of wrong cells.

Five manipulations act on building instances (VGF-Net, Results, "Description of Experimental Dataset"):

* translation: the building moves by ``step_m`` (10 m) along a random axis direction;
* height increase / decrease: its heights change by +-``step_m`` (10 m; a building pushed to the
  ground is gone);
* size dilation / contraction: its footprint grows or shrinks by ``step_m / 2`` on each side,
  rounded half-to-even to whole cells (2 cells = 4 m at 2 m cells; at least one cell);
* creation: a new box building (1-4 steps a side, 1-6 steps tall: 10-40 m, 10-60 m) appears anywhere;
* deletion: the building disappears (the ground map shows through).

Manipulations are drawn at random (each kind equally likely) and applied one after another, an
instance may be hit several times, until the share of wrong cells reaches the target. A draw that
would lower the share (undoing an earlier one, e.g. deleting a created building) is reverted, so
the share grows monotonically and shares up to 80% are reachable. A cell is
*wrong* when ``|prior - true| > tol`` (``WRONG_TOL_M`` = 1 m) over the whole map. The achieved share
is returned; it overshoots the target by at most one manipulation's footprint.

Scale (``scale``): ``"paper"`` (the default) is the paper's fixed rule above, whatever the city.
``"city"`` draws the new heights from the city itself, so that a low-rise city gets low-rise errors
rather than 10-60 m phantom towers: a created building takes the footprint size of a random existing
building and the top height of another (above the ground), and a raised building's top becomes a
height drawn from the city's own building tops above its current one (none higher: left as it is).
The other manipulations are the same in both. A city without buildings falls back to the paper's rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

WRONG_TOL_M = 1.0
"""A prior cell counts as wrong when it differs from the truth by more than this (metres)."""
STEP_M = 10.0
"""Size of one manipulation step (paper: 10 m)."""
KINDS = ("translate", "height_up", "height_down", "dilate", "contract", "create", "delete")
"""The seven draws; height_up/down and dilate/contract are the two directions of two of the five kinds."""
_KIND_P = np.array([2, 1, 1, 1, 1, 2, 2], dtype=float)  # each of the five manipulations equally likely
SCALES = ("paper", "city")
"""How added and raised buildings are sized (module docstring)."""


@dataclass
class Disturbance:
    prior: np.ndarray
    """float32 (H, W) disturbed heights (metres)."""
    share: float
    """Achieved share of wrong cells, ``mean(|prior - true| > tol)``."""
    target: float
    n_ops: int
    counts: dict


def wrong_share(prior: np.ndarray, true: np.ndarray, tol: float = WRONG_TOL_M) -> float:
    """Share of cells with ``|prior - true| > tol`` (NaN in the prior counts as wrong)."""
    d = np.abs(np.asarray(prior, np.float64) - np.asarray(true, np.float64))
    return float(np.mean(~(d <= tol)))


def disturb(
    true: np.ndarray,
    instances: np.ndarray,
    target: float,
    seed: int,
    res: float = 2.0,
    ground: np.ndarray | None = None,
    step_m: float = STEP_M,
    tol: float = WRONG_TOL_M,
    max_ops: int = 100000,
    scale: str = "paper",
) -> Disturbance:
    """Disturb ``true`` (float32 (H, W) metres) until ``target`` (0..0.8) of its cells are wrong.

    Args:
        instances: int (H, W) building ids of ``true`` (0 = not a building), e.g. ``City.instance_map()``.
        target: wanted share of wrong cells.
        seed: makes the result deterministic.
        res: metres per cell (the 10 m steps are converted to cells with it).
        ground: heights without buildings (what a deleted or moved building leaves behind); default 0.
        scale: ``"paper"`` (fixed 10 m steps) or ``"city"`` (heights and sizes from the city; module
            docstring).
    """
    if not 0.0 <= target <= 0.95:
        raise ValueError(f"target share must be in [0, 0.95], got {target}")
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
    true = np.asarray(true, dtype=np.float32)
    H, W = true.shape
    ground = np.zeros_like(true) if ground is None else np.asarray(ground, dtype=np.float32)
    prior = true.copy()
    inst = np.asarray(instances, dtype=np.int32).copy()
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xD157])
    n_total = H * W
    wrong = np.abs(prior - true) > tol
    n_wrong = int(wrong.sum())
    step_c = max(int(round(step_m / res)), 1)
    grow_c = max(int(round(step_m / 2 / res)), 1)
    # bounding boxes of instances, kept up to date
    objs = ndimage.find_objects(inst)
    boxes = {i + 1: s for i, s in enumerate(objs) if s is not None}
    next_id = int(inst.max()) + 1
    counts = dict.fromkeys(KINDS, 0)
    n_ops = 0
    p = _KIND_P / _KIND_P.sum()
    pad = step_c + grow_c + 1
    tops, sizes = _city_scale(true, ground, inst, boxes) if scale == "city" else (None, None)
    noop = False

    def region(sl):
        r0 = max(sl[0].start - pad, 0)
        r1 = min(sl[0].stop + pad, H)
        c0 = max(sl[1].start - pad, 0)
        c1 = min(sl[1].stop + pad, W)
        return slice(r0, r1), slice(c0, c1)

    while n_wrong < target * n_total and n_ops < max_ops:
        kind = KINDS[int(rng.choice(len(KINDS), p=p))]
        ids = list(boxes.keys())
        if kind != "create" and not ids:
            kind = "create"
        if kind == "create":
            if sizes is not None:
                d, w = (int(v) for v in sizes[int(rng.integers(len(sizes)))])
            else:
                w = int(rng.integers(max(int(step_m / res), 1), max(int(4 * step_m / res), 2) + 1))
                d = int(rng.integers(max(int(step_m / res), 1), max(int(4 * step_m / res), 2) + 1))
            r0 = int(rng.integers(0, max(H - d, 1)))
            c0 = int(rng.integers(0, max(W - w, 1)))
            sl = (slice(r0, min(r0 + d, H)), slice(c0, min(c0 + w, W)))
            reg = region(sl)
            before = int(wrong[reg].sum())
            snap = (reg, prior[reg].copy(), inst[reg].copy(), next_id, None)
            h = (
                float(tops[int(rng.integers(len(tops)))])
                if tops is not None
                else float(step_m * rng.integers(1, 7))
            )
            prior[sl] = np.maximum(prior[sl], ground[sl] + h)
            inst[sl] = next_id
            boxes[next_id] = sl
            next_id += 1
        else:
            k = ids[int(rng.integers(len(ids)))]
            sl = boxes[k]
            reg = region(sl)
            before = int(wrong[reg].sum())
            snap = (reg, prior[reg].copy(), inst[reg].copy(), k, sl)
            sub_i = inst[reg]
            m = sub_i == k
            if not m.any():
                del boxes[k]
                continue
            sub_p = prior[reg]
            sub_g = ground[reg]
            if kind == "translate":
                axis = int(rng.integers(2))
                sgn = 1 if rng.random() < 0.5 else -1
                shift = (sgn * step_c, 0) if axis == 0 else (0, sgn * step_c)
                vals = np.where(m, sub_p, 0.0)
                m2 = ndimage.shift(m.astype(np.uint8), shift, order=0, mode="constant", cval=0).astype(bool)
                v2 = ndimage.shift(vals, shift, order=0, mode="constant", cval=0.0)
                sub_p[m] = sub_g[m]
                sub_i[m] = 0
                sub_p[m2] = np.maximum(v2[m2], sub_g[m2])
                sub_i[m2] = k
            elif kind == "height_up" and tops is not None:
                now = float((sub_p[m] - sub_g[m]).max())
                higher = tops[tops > now + tol]
                noop = not len(higher)  # the city's tallest already: nothing to raise it to
                if not noop:
                    sub_p[m] = np.maximum(
                        sub_p[m] + float(higher[int(rng.integers(len(higher)))]) - now, sub_g[m]
                    )
            elif kind in ("height_up", "height_down"):
                dh = step_m if kind == "height_up" else -step_m
                sub_p[m] = np.maximum(sub_p[m] + dh, sub_g[m])
                gone = m & (sub_p <= sub_g + 1e-3)
                sub_i[gone] = 0
            elif kind == "dilate":
                m2 = ndimage.binary_dilation(m, iterations=grow_c)
                top = float(sub_p[m].max())
                new = m2 & ~m
                sub_p[new] = np.maximum(sub_p[new], top)
                sub_i[new] = k
            elif kind == "contract":
                m2 = ndimage.binary_erosion(m, iterations=grow_c)
                gone = m & ~m2
                sub_p[gone] = sub_g[gone]
                sub_i[gone] = 0
            else:  # delete
                sub_p[m] = sub_g[m]
                sub_i[m] = 0
            prior[reg] = sub_p
            inst[reg] = sub_i
            nz = np.argwhere(sub_i == k)
            if len(nz) == 0:
                del boxes[k]
            else:
                (a0, b0), (a1, b1) = nz.min(0), nz.max(0)
                boxes[k] = (
                    slice(reg[0].start + a0, reg[0].start + a1 + 1),
                    slice(reg[1].start + b0, reg[1].start + b1 + 1),
                )
        n_ops += 1
        if noop:  # drawn but changed nothing: not counted as a manipulation
            noop = False
            continue
        after_mask = np.abs(prior[reg] - true[reg]) > tol
        after = int(after_mask.sum())
        if after < before:  # an undo of an earlier manipulation: revert it, keep the share growing
            reg0, p0, i0, key, box = snap
            prior[reg0] = p0
            inst[reg0] = i0
            if kind == "create":
                boxes.pop(key, None)
                next_id = key
            else:
                boxes[key] = box
            continue
        wrong[reg] = after_mask
        n_wrong += after - before
        counts[kind] += 1
    return Disturbance(prior=prior, share=n_wrong / n_total, target=float(target), n_ops=n_ops, counts=counts)


def _city_scale(
    true: np.ndarray, ground: np.ndarray, inst: np.ndarray, boxes: dict
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The city's own building tops above the ground (metres, one per instance) and footprint sizes
    (rows, cols of each instance's box), or ``(None, None)`` for a city without buildings."""
    if not boxes:
        return None, None
    ids = np.array(sorted(boxes), dtype=np.int64)
    above = np.asarray(true, np.float64) - np.asarray(ground, np.float64)
    tops = ndimage.maximum(above, labels=inst, index=ids)
    sizes = np.array(
        [[boxes[k][0].stop - boxes[k][0].start, boxes[k][1].stop - boxes[k][1].start] for k in ids]
    )
    keep = np.asarray(tops) > 0
    if not keep.any():
        return None, None
    return np.asarray(tops, np.float64)[keep], sizes[keep]


INDOOR_STEP_M = 0.5
INDOOR_TOL_M = 0.2


def disturb_city(city, target: float, seed: int, res: float | None = None, **kwargs) -> Disturbance:
    """:func:`disturb` on a :class:`~sim.city.City`'s navigation map (default resolution).

    Indoors the step is 0.5 m and the wrong-cell tolerance 0.2 m unless given.
    """
    res = city.nav_res if res is None else res
    if city.indoor:
        kwargs.setdefault("step_m", INDOOR_STEP_M)
        kwargs.setdefault("tol", INDOOR_TOL_M)
    return disturb(
        city.height_map(res),
        city.instance_map(res),
        target,
        seed,
        res=res,
        ground=city.ground_map(res),
        **kwargs,
    )
