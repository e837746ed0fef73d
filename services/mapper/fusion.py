"""Global height-map fusion for one drone: cut the window, build the model inputs, write back.

(The map type and its tiles are :mod:`services.mapper.gridmap`, the model's inputs
:mod:`services.mapper.inputs`, the window geometry ``common.window``, the rays ``raycast``.)

One mapping moment (:meth:`Fuser.step`):

1. cut the rotated ``W x W`` window ahead of the drone out of the global map
   (:func:`common.window.cut_window_any`: the nearest cell on a map of the window's cell size, the
   max of the map cells under each window cell on a finer map); unknown cells become
   ``height_map = 0, known = 0``. The window keeps the model's cell (2 m) whatever the map's;
2. project the SLAM keypoints (world ``x, y, z``) into the window
   (:func:`common.window.world_to_window`), keep those inside it, most precise first,
   pad / truncate to the model's ``N`` with ``kp_valid``;
3. resize the camera image to 224 x 224 RGB float in [0, 1];
4. run the backend with ``offset_in`` = the ``offset_out`` of this drone's previous moment (the
   state the paper carries; the map memory ``M^r_t`` is the global map itself, read back in 1.);
5. write each window cell of ``height_out`` that the camera saw (``view_mask``, :func:`visible_only`)
   back with the blending rule below (:func:`common.window.window_to_map`): on a map of the window's
   cell size into the global cell it was cut from (the exact inverse of step 1, so a rotated window
   does not move building edges); on a finer map into every map cell whose centre it covers; on a
   coarser one each map cell takes the max of the window cells in it; bump the map version;
6. carve free space (below);
7. raise the cells holding keypoints to their keypoint floor (below) and return the tile (bounding
   box of the changed cells).

A moment is two halves around the model: :meth:`Fuser.begin` (1-3) and :meth:`Fuser.finish` (5-7).
:func:`step_batch` runs several drones' moments (one per drone, each cut from its own map) through
the model in one backend call: their inputs concatenated along the batch dimension (the exported
model's is dynamic), the outputs split, each written back by its own fuser. The results are those of
one :meth:`Fuser.step` per moment, to the float rounding of the engine's batched kernels.

Blending rule (per global cell, documented in docs/CONTRACTS.md's mapper section). The default,
``blend="raise"``, takes a model output ``m`` above the cell's height at once and averages one below
it with the running weighted mean; ``blend="mean"`` averages both ways; ``blend="replace"`` is the
memory the model is trained with: a cell seen in the window takes ``m``. Each rule is one pure
function of :data:`BLEND_RULES` (a new rule is one entry there). Weight, count and confidence are kept
as below in every rule::

    w   = weight of the cell      (0 for unknown, prior_weight * prior confidence for a known prior cell)
    a   = obs_weight              (weight of one model observation)
    h  <- m                              if the cell is unknown (w == 0 or h is NaN)
    h  <- m                              if m > h and blend == "raise"
    h  <- h + (m - h) * a / (w + a)      otherwise (running weighted mean)
    w  <- min(w + a, weight_cap)
    n  <- n + 1                          (observation count)
    confidence = w / weight_cap          in [0, 1]

The weight grows with every observation, so a well observed cell moves down less at each moment
(noise averages out), but it is capped, so the newest observation always moves the cell by at least
``a / (weight_cap + a)`` and the map still follows a changed scene. Raising at once (``raise``) makes a
building the prior lacks block the planner the first time the model sees it, but also keeps every
cell the model once blurred a wall into (at 10 m such a cell closes a street). With simulated
keypoints, whose floor catches the buildings, ``mean`` flew a few more validation episodes; with the
SLAM service's sparser, later keypoints it collided with buildings the prior lacks (the first
sight halves them), 32 of 40 against 36 with ``raise`` (README). Cells the drone never saw keep the
prior (height and confidence) untouched; cells unknown in the prior and never seen stay NaN.

Keypoint floor (``kp_floor`` > 0, default 2): after blending, every global cell that holds a keypoint
is raised to at least ``z - kp_floor * sigma`` of its highest keypoint (:func:`grid_keypoint_floor`:
a surface point seen there bounds the column from below; sigma 1 m when the keypoints carry none).
It works on the global grid, the cell the point lies in, not on the rotated window.

Free-space carving (``carve``, default on; needs the camera centre): the ray from the camera to a
keypoint crossed free space, up to ``carve_sigma`` of the keypoint's sigmas short of it (triangulation
is least sure along the ray). :class:`services.mapper.raycast.FreeSpace` keeps, per 0.5 m sub-cell
(``carve_cell_m``), the lowest height a ray passed over it, over all moments; after blending a cell is
lowered to the highest such evidence of its sub-cells when it is higher (only once every sub-cell has
some); the keypoint floor, applied after it, keeps a cell holding a keypoint at its floor. The
sub-cell rule is what makes it safe: a single ray proves free only the strip it crossed, and a 2 m
cell on a building's edge is half street, half roof; a street cell beside a wall is still freed once
rays covered it. The model sometimes raises a roof next to the drone to a wall (a hallucinated
obstacle closes the street at 10 m); carving takes it down again once keypoint rays have passed over
it, which a real wall never lets them do.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from common.window import (
    WindowSpec,
    cut_window_any,
    window_cell_centers,
    window_to_map,
    world_to_window,
)
from services.mapper.backends import Backend, BackendError
from services.mapper.gridmap import GridMap, Tile
from services.mapper.inputs import prepare_depth, prepare_image, select_keypoints
from services.mapper.raycast import CameraView, FreeSpace

BlendRule = Callable[[np.ndarray, np.ndarray, np.ndarray, np.float32], np.ndarray]
"""``rule(h, w, m, a) -> h'``: the new height of the known cells a window writes into, from their
heights ``h`` and weights ``w`` (float32 (M,) metres, weights) and the model's output ``m`` (float32
(M,) metres); ``a`` is ``obs_weight``. Pure; unknown cells take ``m`` whatever the rule, and weight,
count and confidence are kept the same way for every rule (module docstring)."""


def _blend_mean(h: np.ndarray, w: np.ndarray, m: np.ndarray, a: np.float32) -> np.ndarray:
    """Running weighted mean: ``h + (m - h) * a / (w + a)``."""
    return h + (m - h) * (a / (w + a))


def _blend_raise(h: np.ndarray, w: np.ndarray, m: np.ndarray, a: np.float32) -> np.ndarray:
    """An obstacle seen is believed at once (``m > h`` takes ``m``); lowering is the running mean."""
    return np.where(m > h, m, _blend_mean(h, w, m, a))


def _blend_replace(h: np.ndarray, w: np.ndarray, m: np.ndarray, a: np.float32) -> np.ndarray:
    """The model's output (the memory the model is trained with)."""
    return m


BLEND_RULES: dict[str, BlendRule] = {
    "mean": _blend_mean,
    "raise": _blend_raise,
    "replace": _blend_replace,
}
"""The blending rules of :attr:`FusionParams.blend` by name: the one place a rule is added."""


@dataclass(frozen=True)
class FusionParams:
    """How model windows are blended into the global map."""

    window: WindowSpec = field(default_factory=WindowSpec, metadata={"cli": False})
    """The model's window (size W in cells, cell size in metres)."""
    prior_weight: float = 1.0
    """Weight of a known prior cell, in observations (times the prior's own confidence when it has one)."""
    obs_weight: float = 1.0
    """Weight of one model observation."""
    weight_cap: float = 8.0
    """Largest weight a cell reaches; the newest observation always counts at least obs/(cap+obs)."""
    kp_floor: float = 2.0
    """Keypoint floor, in keypoint sigmas; > 0: after blending, every map cell holding a keypoint is
    raised to at least the keypoint's height minus ``kp_floor`` times its sigma (1 m when not given): a
    surface point seen there bounds its column from below. 0 = off (the model's output as it is)."""
    view_mask: bool = True
    """Write back only the window cells the camera saw: a cell whose centre, on the ground or at the
    model's height, projects into the image (needs :meth:`Fuser.step`'s ``view``). The near corners of
    the window (about a fifth of it with a 90 degree camera pitched 30 degrees down) are outside the
    image; what the model says there is a guess, and a guessed wall beside the drone closes streets."""
    carve: bool = True
    """Free-space carving (module docstring): after blending, a cell is lowered to the highest height the
    rays from the camera to the keypoints passed over its sub-cells, once all of them have some (needs
    the camera: :meth:`Fuser.step`'s ``view``)."""
    carve_sigma: float = 3.0
    """A keypoint's ray is taken as free up to ``carve_sigma`` of its sigmas short of the point."""
    carve_cell_m: float = 0.5
    """Side (m) of the sub-cells the free-space evidence is kept on (:class:`FreeSpace.for_map`): a cell
    is carved once rays passed low over each of its sub-cells. On the 2 m navigation grid 0.5 m (4 x 4
    sub-cells) flew 62 of 80 validation episodes at 10 m against 57 with whole cells and their 3 x 3
    neighbourhood (README)."""
    support_m: float = 0.0
    """Keypoint support, metres; > 0: the model's window is written back only in the cells within this
    distance of a keypoint it was given at that moment (the others keep the map's height): a change the
    sparse geometry does not back is not taken. 0 = off (every seen cell). For terrain the model was not
    trained on (``pipeline.navigate --fusion.support-m``)."""
    blend: str = "raise"
    """Blending rule, a name of :data:`BLEND_RULES`: ``raise`` (the default): a higher model output is
    taken at once, a lower one averaged in with the running weighted mean; ``mean``: running weighted
    mean both ways; ``replace``: a cell seen in the window takes the model's output (the memory the
    model is trained with)."""

    def __post_init__(self) -> None:
        if self.blend not in BLEND_RULES:
            raise ValueError(f"FusionParams.blend must be one of {tuple(BLEND_RULES)}, got {self.blend!r}")
        for name in (
            "prior_weight",
            "obs_weight",
            "weight_cap",
            "kp_floor",
            "carve_sigma",
            "carve_cell_m",
            "support_m",
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"FusionParams.{name} must be a finite number >= 0, got {v!r}")
        if self.obs_weight <= 0:
            raise ValueError(f"FusionParams.obs_weight must be > 0, got {self.obs_weight}")
        if self.weight_cap < self.obs_weight:
            raise ValueError(
                f"FusionParams.weight_cap ({self.weight_cap}) must be >= obs_weight ({self.obs_weight})"
            )


@dataclass
class StepResult:
    """What one mapping moment produced (timings in milliseconds)."""

    tile: Tile | None
    window_in: np.ndarray
    """float32 (W, W) the window cut from the map before the step (NaN unknown)."""
    window_out: np.ndarray
    """float32 (W, W) the model's ``height_out``."""
    offset_out: np.ndarray
    n_keypoints: int
    """Keypoints that fell inside the window and were used."""
    prepare_ms: float
    model_ms: float
    """The model call's time; of a batched call (:func:`step_batch`) its share, call time / batch size."""
    write_ms: float
    batch_size: int = 1
    """Moments in the model call that ran this one (1: alone)."""


def visible_only(
    window: np.ndarray, pose: tuple[float, float, float], view: CameraView, spec: WindowSpec
) -> np.ndarray:
    """``window`` (W, W) metres with NaN in every cell the camera did not see: neither the cell's
    centre on the ground nor at its height in ``window`` projects into the image. A copy."""
    out = np.array(window, dtype=np.float32, copy=True).reshape(spec.size, spec.size)
    c = window_cell_centers(pose[:2], float(pose[2]), spec).reshape(-1, 2)
    top = np.nan_to_num(out.reshape(-1), nan=0.0, posinf=0.0, neginf=0.0)
    seen = view.sees(np.c_[c, np.zeros(len(c))]) | view.sees(np.c_[c, top])
    out[~seen.reshape(out.shape)] = np.nan
    return out


def supported_only(
    window: np.ndarray, keypoints: np.ndarray, kp_valid: np.ndarray, radius_cells: float
) -> np.ndarray:
    """``window`` (W, W) with NaN in every cell whose centre is farther than ``radius_cells`` from each
    valid keypoint (``keypoints`` (N, 3) window ``(u, v, h)``, ``kp_valid`` (N,)). A copy."""
    out = np.array(window, dtype=np.float32, copy=True)
    pts = np.asarray(keypoints, dtype=np.float64).reshape(-1, 3)[np.asarray(kp_valid).reshape(-1) > 0.5]
    W = out.shape[0]
    if len(pts) == 0:
        out[:] = np.nan
        return out
    v, u = np.mgrid[0:W, 0:W] + 0.5
    d2 = (u[..., None] - pts[:, 0]) ** 2 + (v[..., None] - pts[:, 1]) ** 2
    out[d2.min(axis=-1) > radius_cells**2] = np.nan
    return out


def _union(
    a: tuple[int, int, int, int] | None, b: tuple[int, int, int, int] | None
) -> tuple[int, int, int, int] | None:
    """The bounding box ``(r0, r1, c0, c1)`` of two boxes, either of which may be None."""
    if a is None or b is None:
        return b if a is None else a
    return min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])


def grid_keypoint_floor(
    pts: np.ndarray,
    sigma: np.ndarray | None,
    n_sigma: float,
    origin: tuple[float, float],
    res: float,
    shape: tuple[int, int],
    default_sigma: float = 1.0,
) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """The keypoint floor on a global grid of ``shape``: ``(box, floor)`` with ``box = (r0, r1, c0, c1)``
    the cells holding a usable keypoint and ``floor`` float64 ``(r1 - r0, c1 - c0)`` the highest
    ``z - n_sigma * sigma`` of the keypoints ``pts`` (M, 3) world metres in each cell (``-inf`` where
    none); None when no keypoint on the map has a bound above 0."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    sig = np.full(len(p), default_sigma) if sigma is None else np.asarray(sigma, np.float64).reshape(-1)
    if sig.shape[0] != p.shape[0]:
        raise ValueError(f"kp_sigma has {sig.shape[0]} values for {p.shape[0]} keypoints")
    lb = p[:, 2] - n_sigma * np.where(np.isfinite(sig), sig, np.inf)
    c = np.floor((p[:, 0] - origin[0]) / res)
    r = np.floor((p[:, 1] - origin[1]) / res)
    ok = np.isfinite(lb) & np.isfinite(r) & np.isfinite(c) & (lb > 0)
    ok &= (r >= 0) & (r < shape[0]) & (c >= 0) & (c < shape[1])
    if not ok.any():
        return None
    r, c, lb = r[ok].astype(np.int64), c[ok].astype(np.int64), lb[ok]
    r0, c0 = int(r.min()), int(c.min())
    floor = np.full((int(r.max()) + 1 - r0, int(c.max()) + 1 - c0), -np.inf)
    np.maximum.at(floor, (r - r0, c - c0), lb)
    return (r0, r0 + floor.shape[0], c0, c0 + floor.shape[1]), floor


class Fuser:
    """Map fusion for one drone: the global map plus the state carried between moments.

    Args:
        gmap: the drone's map (the fuser changes it in place).
        params: blending and window parameters.
        n_keypoints: the model's N.
        uses_depth: whether the model takes ``depth``.
    """

    def __init__(
        self, gmap: GridMap, params: FusionParams, n_keypoints: int, uses_depth: bool = False
    ) -> None:
        if n_keypoints < 1:
            raise ValueError(f"n_keypoints must be >= 1, got {n_keypoints}")
        self.map = gmap
        self.params = params
        self.n_keypoints = int(n_keypoints)
        self.uses_depth = bool(uses_depth)
        self.offset = np.zeros(3, np.float32)
        """``offset_out`` of the previous moment, fed as the next ``offset_in``."""
        self.moments = 0
        self.free: FreeSpace | None = None
        """Free-space evidence of the keypoint rays so far (carving); made at the first carve."""

    def reset_state(self) -> None:
        """Forget the carried keypoint offset and the free-space evidence (new prior, restarted drone)."""
        self.offset = np.zeros(3, np.float32)
        self.free = None

    def set_map(self, gmap: GridMap) -> None:
        self.map = gmap
        self.reset_state()

    def prepare(
        self,
        pose: tuple[float, float, float],
        image: np.ndarray,
        kp_world: np.ndarray | None,
        kp_sigma: np.ndarray | None = None,
        depth: np.ndarray | None = None,
    ) -> tuple[dict[str, np.ndarray], np.ndarray, int]:
        """Model inputs for the moment: ``(inputs, window_in, n_used_keypoints)``.

        Args:
            pose: drone ``(x, y, yaw)`` metres, radians.
            image: camera image (see :func:`prepare_image`).
            kp_world: float (M, 3) SLAM keypoints in the world (x, y, z metres), or None.
            kp_sigma: float (M,) their uncertainty, metres, or None.
            depth: float (H, W) metres (RGB-D models only).
        """
        x, y, yaw = (float(v) for v in pose)
        if not np.isfinite([x, y, yaw]).all():
            raise ValueError(f"drone pose must be finite, got {pose}")
        spec = self.params.window
        m = self.map
        win = cut_window_any(m.heights, m.origin, m.res, (x, y), yaw, spec)
        known = np.isfinite(win)
        if kp_world is not None and len(kp_world):
            uvh = world_to_window(np.asarray(kp_world, dtype=np.float64).reshape(-1, 3), (x, y), yaw, spec)
        else:
            uvh = np.zeros((0, 3))
        kp, kp_valid, n_used = select_keypoints(uvh, self.n_keypoints, spec.size, kp_sigma)
        inputs = {
            "image": prepare_image(image),
            "height_map": np.where(known, win, np.float32(0))[None, None].astype(np.float32),
            "known": known.astype(np.float32)[None, None],
            "keypoints": kp,
            "kp_valid": kp_valid,
            "offset_in": self.offset[None].copy(),
        }
        if self.uses_depth:
            if depth is None:
                raise ValueError("this model takes depth, but the frame carries none")
            inputs["depth"] = prepare_depth(depth)
        return inputs, win, n_used

    def write_back(
        self, pose: tuple[float, float, float], height_out: np.ndarray, offset_out: np.ndarray | None = None
    ) -> Tile | None:
        """Blend a refined window into the map (module docstring) and carry the offset.

        Args:
            pose: the drone pose the window was cut at.
            height_out: float (W, W) (or (1, 1, W, W)) refined heights, metres; non-finite cells are skipped.
            offset_out: float (3,) the model's offset for the next moment (None keeps the current one).

        Returns:
            The tile of changed cells, or None when the window missed the map entirely.
        """
        spec, p, m = self.params.window, self.params, self.map
        out = np.asarray(height_out, dtype=np.float32).reshape(spec.size, spec.size)
        if offset_out is not None:
            off = np.asarray(offset_out, dtype=np.float32).reshape(-1)[:3]
            self.offset = off.copy() if np.isfinite(off).all() else np.zeros(3, np.float32)
        self.moments += 1
        rows, cols, obs = window_to_map(m.shape, m.origin, m.res, pose[:2], float(pose[2]), spec, out)
        if rows.size == 0:
            return None
        h = m.heights[rows, cols]
        w = m.weight[rows, cols]
        a = np.float32(p.obs_weight)
        unknown = ~np.isfinite(h) | (w <= 0)
        m.heights[rows, cols] = np.where(unknown, obs, BLEND_RULES[p.blend](h, w, obs, a))
        m.weight[rows, cols] = np.minimum(np.where(unknown, 0, w) + a, np.float32(p.weight_cap))
        m.count[rows, cols] += 1
        m.version += 1
        return self.tile(int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1)

    def tile(self, r0: int, r1: int, c0: int, c1: int) -> Tile:
        """Rows ``r0:r1``, cols ``c0:c1`` of the map as a :class:`Tile` (copies) at the current version."""
        m = self.map
        return Tile(
            r0=r0,
            c0=c0,
            heights=m.heights[r0:r1, c0:c1].copy(),
            confidence=np.clip(m.weight[r0:r1, c0:c1] / np.float32(self.params.weight_cap), 0, 1).astype(
                np.float32
            ),
            version=m.version,
            origin=m.origin,
            res=m.res,
            map_shape=m.shape,
        )

    def raise_floor(
        self, kp_world: np.ndarray, kp_sigma: np.ndarray | None = None, bump: bool = True
    ) -> tuple[int, int, int, int] | None:
        """Raise every global cell holding a keypoint to its keypoint floor (:func:`grid_keypoint_floor`);
        ``(r0, r1, c0, c1)`` of the raised cells or None."""
        m = self.map
        got = grid_keypoint_floor(kp_world, kp_sigma, self.params.kp_floor, m.origin, m.res, m.shape)
        if got is None:
            return None
        (r0, r1, c0, c1), floor = got
        h = m.heights[r0:r1, c0:c1]
        return self._set_cells((r0, r1, c0, c1), floor, np.isfinite(h) & (floor > h), bump)

    def carve(
        self,
        camera: np.ndarray,
        kp_world: np.ndarray,
        kp_sigma: np.ndarray | None = None,
        bump: bool = True,
        also: tuple[int, int, int, int] | None = None,
    ) -> tuple[int, int, int, int] | None:
        """Free-space carving of the global map (module docstring); ``(r0, r1, c0, c1)`` of the lowered
        cells, or None when none changed. Bumps the version when it changes the map and ``bump`` (a
        moment whose write-back bumped it already counts once).

        The bounds are applied where this moment's rays added evidence and, with ``also`` (the cells
        the write-back just changed), there too: a cell carved before and raised again by the model
        is carved again even when no ray of this moment passed over it.

        Args:
            camera: (3,) camera centre in the world, metres.
            kp_world: (M, 3) the moment's keypoints; kp_sigma: (M,) their sigmas (1 m when None).
        """
        p, m = self.params, self.map
        if self.free is None or self.free.shape != m.shape:
            self.free = FreeSpace.for_map(m.shape, m.origin, m.res, p.carve_cell_m)
        pts = np.asarray(kp_world, dtype=np.float64).reshape(-1, 3)
        box = self.free.add(camera, pts, kp_sigma, p.carve_sigma)
        box = _union(box, also)
        if box is None:
            return None
        r0, r1, c0, c1 = box
        h = m.heights[r0:r1, c0:c1]
        new = self.free.bound(box)
        return self._set_cells(box, new, np.isfinite(h) & (h > new), bump)

    def _set_cells(
        self, box: tuple[int, int, int, int], values: np.ndarray, mask: np.ndarray, bump: bool
    ) -> tuple[int, int, int, int] | None:
        """Set the ``mask`` cells of the map's ``box`` to ``values`` (both box-shaped); bump the version
        when any changed and ``bump``; the box of the changed cells, or None."""
        if not mask.any():
            return None
        r0, r1, c0, c1 = box
        self.map.heights[r0:r1, c0:c1][mask] = values[mask]
        if bump:
            self.map.version += 1
        rr, cc = np.nonzero(mask)
        return r0 + int(rr.min()), r0 + int(rr.max()) + 1, c0 + int(cc.min()), c0 + int(cc.max()) + 1

    def begin(
        self,
        pose: tuple[float, float, float],
        image: np.ndarray,
        kp_world: np.ndarray | None,
        kp_sigma: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        view: CameraView | None = None,
    ) -> Prepared:
        """The first half of a mapping moment (steps 1-3 of the module docstring): the window cut and
        the model inputs (batch 1), to be run by a backend and handed to :meth:`finish`.

        Raises:
            ValueError: a pose that is not finite, or no depth for a depth model (the map is untouched).
        """
        t0 = time.perf_counter()
        inputs, win, n_used = self.prepare(pose, image, kp_world, kp_sigma, depth)
        return Prepared(
            fuser=self,
            inputs=inputs,
            window_in=win,
            n_keypoints=n_used,
            pose=(float(pose[0]), float(pose[1]), float(pose[2])),
            kp_world=kp_world,
            kp_sigma=kp_sigma,
            view=view,
            version=self.map.version,
            map_id=id(self.map),
            prepare_ms=(time.perf_counter() - t0) * 1e3,
        )

    def finish(
        self, prep: Prepared, out: Mapping[str, np.ndarray], model_ms: float = 0.0, batch_size: int = 1
    ) -> StepResult:
        """The second half of a mapping moment (steps 5-7): view mask, keypoint support, write-back,
        carving and the keypoint floor, from the model's outputs for ``prep`` (batch 1: ``height_out``
        (1, 1, W, W), ``offset_out`` (1, 3)).

        ``model_ms`` and ``batch_size`` go into the result as they are (the share of one moment of a
        batched model call, and the size of that call).

        Raises:
            ValueError: ``prep`` was made by another fuser, or the map changed since (another moment
                or a new map in between: the window would be written where it was not cut).
        """
        if prep.fuser is not self:
            raise ValueError("Fuser.finish: the moment was prepared by another fuser")
        if prep.map_id != id(self.map) or prep.version != self.map.version:
            raise ValueError(
                f"Fuser.finish: the map changed since the moment was prepared (version {prep.version} "
                f"then, {self.map.version} now)"
            )
        t2 = time.perf_counter()
        pose, view, kp_world, kp_sigma = prep.pose, prep.view, prep.kp_world, prep.kp_sigma
        refined = out["height_out"][0, 0]
        if self.params.view_mask and view is not None:
            refined = visible_only(refined, pose, view, self.params.window)
        if self.params.support_m > 0:
            r = self.params.support_m / self.params.window.cell
            refined = supported_only(refined, prep.inputs["keypoints"][0], prep.inputs["kp_valid"][0], r)
        tile = self.write_back(pose, refined, out["offset_out"][0])
        if self.params.carve and view is not None:
            written = None if tile is None else tile.box
            pts = np.zeros((0, 3)) if kp_world is None else kp_world
            box = self.carve(view.centre, pts, kp_sigma, bump=tile is None, also=written)
            if box is not None:
                tile = self.tile(*_union(box, written))
        # the floor last: a cell holding a keypoint ends at least at its floor, carved or not
        if self.params.kp_floor > 0 and kp_world is not None and len(kp_world):
            fbox = self.raise_floor(kp_world, kp_sigma, bump=tile is None)
            if fbox is not None:
                tile = self.tile(*_union(fbox, None if tile is None else tile.box))
        t3 = time.perf_counter()
        return StepResult(
            tile=tile,
            window_in=prep.window_in,
            window_out=out["height_out"][0, 0],
            offset_out=self.offset.copy(),
            n_keypoints=prep.n_keypoints,
            prepare_ms=prep.prepare_ms,
            model_ms=model_ms,
            write_ms=(t3 - t2) * 1e3,
            batch_size=batch_size,
        )

    def step(
        self,
        backend: Backend,
        pose: tuple[float, float, float],
        image: np.ndarray,
        kp_world: np.ndarray | None,
        kp_sigma: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        view: CameraView | None = None,
    ) -> StepResult:
        """One whole mapping moment: cut, model, write back, carve (see the module docstring):
        :meth:`begin`, the backend, :meth:`finish`.

        ``view`` is the moment's camera (pose, intrinsics, image size); without it every window cell
        is written and nothing is carved."""
        prep = self.begin(pose, image, kp_world, kp_sigma, depth, view)
        t1 = time.perf_counter()
        out = backend.step(prep.inputs)
        model_ms = (time.perf_counter() - t1) * 1e3
        return self.finish(prep, out, model_ms)


@dataclass
class Prepared:
    """One drone's moment cut and turned into model inputs (:meth:`Fuser.begin`), waiting for the model."""

    fuser: Fuser
    """The fuser (the drone) it belongs to; its :meth:`Fuser.finish` writes it back."""
    inputs: dict[str, np.ndarray]
    """The model inputs by contract name, batch 1 (``services.mapper.backends``)."""
    window_in: np.ndarray
    """float32 (W, W) the window cut from the map (NaN unknown)."""
    n_keypoints: int
    """Keypoints that fell inside the window and were used."""
    pose: tuple[float, float, float]
    kp_world: np.ndarray | None
    kp_sigma: np.ndarray | None
    view: CameraView | None
    version: int
    """The map version the window was cut at (:meth:`Fuser.finish` refuses a map changed since)."""
    map_id: int
    """``id`` of the map the window was cut from."""
    prepare_ms: float


def infer_batch(backend: Backend, prepared: Sequence[Prepared]) -> tuple[list[dict[str, np.ndarray]], float]:
    """Run several drones' prepared moments through the model in ONE backend call.

    The inputs are concatenated along the batch dimension (dim 0; the exported model's is dynamic),
    the outputs split back into one batch-1 dict per moment, in the order given.

    Returns:
        ``(outputs, model_ms)``: per moment ``{"height_out" (1, 1, W, W), "height_coarse",
        "offset_out" (1, 3)}`` (copies), and the wall time of the one call, milliseconds.

    Raises:
        ValueError: two moments of one fuser (the second would be cut before the first is written
            back), or moments with different input names.
        BackendError: the backend failed, or gave outputs whose batch is not ``len(prepared)``.
        Nothing is written to any map here.
    """
    n = len(prepared)
    if n == 0:
        return [], 0.0
    if len({id(p.fuser) for p in prepared}) < n:
        raise ValueError("infer_batch takes at most one moment per fuser (drone)")
    names = tuple(prepared[0].inputs)
    for p in prepared[1:]:
        if tuple(p.inputs) != names:
            raise ValueError(
                f"moments with different model inputs in one batch: {tuple(p.inputs)} != {names}"
            )
    if n == 1:
        feed = prepared[0].inputs
    else:
        feed = {k: np.concatenate([p.inputs[k] for p in prepared], axis=0) for k in names}
    t0 = time.perf_counter()
    out = backend.step(feed)
    model_ms = (time.perf_counter() - t0) * 1e3
    for name, v in out.items():
        if v.ndim == 0 or v.shape[0] != n:
            raise BackendError(f"model output {name!r} has shape {v.shape} for a batch of {n}")
    if n == 1:
        return [out], model_ms
    return [{k: v[i : i + 1].copy() for k, v in out.items()} for i in range(n)], model_ms


def step_batch(backend: Backend, prepared: Sequence[Prepared]) -> list[StepResult]:
    """Several drones' mapping moments with one model call: :func:`infer_batch`, then each drone's
    :meth:`Fuser.finish` in the order given. Each result's ``model_ms`` is the call's time divided by
    the batch size (the share of one moment), its ``batch_size`` that size.

    The same results as one :meth:`Fuser.step` per moment, to the float rounding of the engine's
    batched kernels (tests/mapper/test_batch.py: <= 1e-4 m on the shipped lite model)."""
    outs, model_ms = infer_batch(backend, prepared)
    n = len(prepared)
    return [p.fuser.finish(p, o, model_ms / n, batch_size=n) for p, o in zip(prepared, outs)]
