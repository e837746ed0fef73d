"""Navigation episodes, in process: a drone flies from a start to a goal on a map it corrects as it goes.

An episode (paper, Table 3) is a city (:mod:`sim.city`), its true navigation map, a rough prior made
with the paper's disturbances (:mod:`sim.disturb`), and a start and a goal at a flight altitude
(10-30 m outdoors, 0.5 m indoors), both in free space in the true map *and* in the prior (an operator
picks them on the map they have), connected in the true map, and (by default) connected in the prior
too: a mission starts only when the map the drone has shows a way. The drone starts with the prior as
its belief. At every moment (every ``sub`` frames) a *mapping method* updates the belief from what the
drone observes, the planner (:class:`services.planner.core.PlannerCore`, D* Lite) repairs its plan
on the changed cells, and the drone (:mod:`pipeline.drone`) follows the new path one frame at a time.

Outcomes, counted apart:

* ``success``: the drone reaches the goal cell within the step budget without a collision;
* ``collision``: it entered a cell whose TRUE height plus the safety clearance reaches the flight
  altitude (the planner's obstacle rule without the radius inflation);
* ``timeout``: the step budget (``budget_factor`` times the true shortest path, plus a slack) ran out;
* ``no_path``: the planner found no path on the belief for ``no_path_patience`` moments in a row (the
  drone hovers and turns on the spot meanwhile, so a mapping method may still find a way).

Moments come every ``sub`` frames (4 m at 5 m/s and 10 Hz, as in the training data) and also whenever
the heading turned by more than ``turn_moment_deg`` since the last one; the drone turns on the spot
before it flies off at a sharp corner (:class:`pipeline.drone.Kinematics`), so it never flies into a
direction its camera has not looked at.

Mapping methods (:data:`METHODS`): ``true_map`` (the upper bound), ``prior`` (no mapping),
``depth_true`` and ``depth_noisy`` (the depth image projected into heights, with the true depth and
with a monocular-like noisy depth), ``kp_fusion`` (the non-learned fusion: SLAM keypoint heights
rasterised into the map), ``kp_carve`` (the same after the mapper's free-space carving from the
keypoint rays) and ``vgf_rgb`` / ``vgf_rgbd`` (the mapper's fusion core,
:class:`services.mapper.fusion.Fuser`, with an ONNX model). A method is any object with the
:class:`MappingMethod` interface; the runner gives it only the inputs it declares in ``needs``.

No Zenoh here: the live closed loop over Zenoh is :mod:`pipeline.demo` and the integration tests.
"""

from __future__ import annotations

import abc
import logging
import math
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from common.window import WindowSpec, world_to_window
from proto import HeightMap, HeightMapTile
from services.mapper.raycast import CameraView, FreeSpace, ray_bounds
from services.planner.core import PlannerCore
from services.planner.costmap import CostmapConfig, build_weights
from sim import city as simcity
from sim import disturb as simdisturb
from sim import render
from sim.kinematics import Body, Kinematics, PathFollower, wrap_angle

log = logging.getLogger("vgf.sim.episodes")

OUTCOMES = ("success", "collision", "timeout", "no_path")
METHODS = (
    "true_map",
    "prior",
    "depth_true",
    "depth_noisy",
    "kp_fusion",
    "kp_carve",
    "vgf_rgb",
    "vgf_rgbd",
)
"""Every mapping method of Table 3, in table order."""
LEARNED = ("vgf_rgb", "vgf_rgbd")

OUTDOOR_DIST_M = (120.0, 240.0)
"""Straight-line start-goal distance outdoors (metres)."""
INDOOR_DIST_M = (8.0, 20.0)
BORDER_M = {False: 40.0, True: 1.5}
"""Start and goal stay this far from the map border (outdoor, indoor)."""


# =====================================================================================================
# Episode definition
# =====================================================================================================


SIM_DRONE = "sim"
"""Drone id of the in-process episodes (the planner core reads the same proto messages as the node)."""


def map_msg(x0: float, y0: float, res: float, heights: np.ndarray, version: int = 0) -> HeightMap:
    """The whole belief map as the ``proto.HeightMap`` the planner node would receive (a copy)."""
    h = np.array(heights, dtype=np.float32, order="C", copy=True)
    conf = np.isfinite(h).astype(np.float32)
    return HeightMap(drone_id=SIM_DRONE, version=version, x0=x0, y0=y0, res=res, heights=h, confidence=conf)


def map_tile(
    x0: float,
    y0: float,
    res: float,
    shape: tuple[int, int],
    r0: int,
    c0: int,
    heights: np.ndarray,
    version: int,
) -> HeightMapTile:
    """A changed block of the belief map as the ``proto.HeightMapTile`` the mapper would publish (a copy)."""
    h = np.array(heights, dtype=np.float32, order="C", copy=True)
    return HeightMapTile(
        drone_id=SIM_DRONE,
        version=version,
        x0=x0,
        y0=y0,
        res=res,
        grid_rows=shape[0],
        grid_cols=shape[1],
        row0=r0,
        col0=c0,
        heights=h,
        confidence=np.isfinite(h).astype(np.float32),
    )


@dataclass
class Episode:
    """One navigation problem. Maps are float32 (H, W) metres on the city's navigation grid."""

    style: str
    city_seed: int
    seed: int
    altitude: float
    indoor: bool
    origin: tuple[float, float]
    res: float
    true_map: np.ndarray
    prior: np.ndarray
    prior_share: float
    """Achieved share of wrong prior cells (``sim.disturb``)."""
    start: tuple[float, float]
    goal: tuple[float, float]
    shortest_m: float
    """Cost of the optimal path on the true map (metres, with the planner's costs)."""
    costmap: CostmapConfig
    ceiling: float | None = None
    """Indoor ceiling height (metres): not part of the 2.5D map, sensed points up there are ignored."""

    def cell(self, x: float, y: float) -> tuple[int, int]:
        return (
            int(math.floor((y - self.origin[1]) / self.res)),
            int(math.floor((x - self.origin[0]) / self.res)),
        )

    def blocked_true(self) -> np.ndarray:
        """bool (H, W): cells the drone must never enter (true height + clearance >= altitude)."""
        return self.true_map + np.float32(self.costmap.clearance) >= np.float32(self.altitude)


class EpisodeError(RuntimeError):
    """No episode fits the request (e.g. no free connected start and goal)."""


def costmap_for(indoor: bool, altitude: float, standoff_m: float | None = None, **overrides) -> CostmapConfig:
    """The planner's costmap of an episode (``standoff_m`` None: the planner's default band; other
    :class:`CostmapConfig` fields in ``overrides``)."""
    return CostmapConfig(
        mode="indoor" if indoor else "outdoor",
        flight_altitude=float(altitude),
        standoff_m=standoff_m,
        **overrides,
    )


def _rng(*parts) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(str(p).encode()) for p in parts])


def make_episode(
    city: simcity.City,
    seed: int,
    altitude: float,
    disturb_share: float = 0.3,
    dist_m: tuple[float, float] | None = None,
    tries: int = 200,
    require_prior_path: bool = True,
    prior: np.ndarray | None = None,
    standoff_m: float | None = None,
    costmap: dict | None = None,
) -> Episode:
    """Draw a start and a goal in ``city`` (deterministic in ``(city, seed, altitude, disturb_share)``).

    Both lie in free space in the true map and in the prior (planner weights > 0), at a straight-line
    distance within ``dist_m``, and the goal is reachable from the start in the true map and (with
    ``require_prior_path``, the default: a mission starts only when the map it has shows a way) in
    the prior. ``prior`` replaces the episode's own disturbance (:func:`city_disturb` with
    ``disturb_share``) by a given float32 (H, W) map, e.g. a dataset sequence's prior. ``standoff_m``
    sets the planner's standoff band (:class:`services.planner.costmap.CostmapConfig`; None: default)
    and ``costmap`` any other of its fields.

    Raises:
        EpisodeError: nothing found in ``tries`` draws.
    """
    res = city.nav_res
    true = city.height_map()
    if prior is None:
        dist = city_disturb(city, disturb_share, seed)
        prior, share = dist.prior, float(dist.share)
    else:
        prior = np.asarray(prior, np.float32)
        if prior.shape != true.shape:
            raise ValueError(f"prior shape {prior.shape} is not the city's map shape {true.shape}")
        share = simdisturb.wrong_share(prior, true)
    cm = costmap_for(city.indoor, altitude, standoff_m, **(costmap or {}))
    w_true = build_weights(true, res, cm)
    w_prior = build_weights(prior, res, cm)
    H, W = true.shape
    border = int(math.ceil(BORDER_M[city.indoor] / res))
    free = (w_true > 0) & (w_prior > 0)
    free[:border] = free[-border:] = False
    free[:, :border] = free[:, -border:] = False
    # connected components of the true free space (8-connected; the planner checks corners)
    lab, _ = ndimage.label(w_true > 0, structure=np.ones((3, 3)))
    cells = np.argwhere(free)
    if len(cells) < 2:
        raise EpisodeError(f"no free cells at {altitude} m in {city.style} seed {city.seed}")
    lo, hi = dist_m or (INDOOR_DIST_M if city.indoor else OUTDOOR_DIST_M)
    rng = _rng("episode", city.style, city.seed, seed, altitude)
    x0, y0 = city.origin
    planner = PlannerCore(cm)
    planner.set_map(map_msg(x0, y0, res, true))
    on_prior = PlannerCore(cm)
    on_prior.set_map(map_msg(x0, y0, res, prior))
    for _ in range(tries):
        a = cells[rng.integers(len(cells))]
        d = np.hypot(*(cells - a).T) * res
        ok = (d >= lo) & (d <= hi) & (lab[cells[:, 0], cells[:, 1]] == lab[a[0], a[1]])
        if not ok.any():
            continue
        b = cells[rng.choice(np.flatnonzero(ok))]
        start = (x0 + (a[1] + 0.5) * res, y0 + (a[0] + 0.5) * res)
        goal = (x0 + (b[1] + 0.5) * res, y0 + (b[0] + 0.5) * res)
        planner.set_goal(*goal)
        planner.set_pose(*start)
        plan = planner.plan()
        if plan is None or plan.status != "ok":
            continue
        if require_prior_path:
            on_prior.set_goal(*goal)
            on_prior.set_pose(*start)
            p2 = on_prior.plan()
            if p2 is None or p2.status != "ok":
                continue
        return Episode(
            style=city.style,
            city_seed=int(city.seed),
            seed=int(seed),
            altitude=float(altitude),
            indoor=bool(city.indoor),
            origin=(float(x0), float(y0)),
            res=float(res),
            true_map=true,
            prior=prior,
            prior_share=share,
            start=start,
            goal=goal,
            shortest_m=float(plan.cost),
            costmap=cm,
            ceiling=city.ceiling,
        )
    raise EpisodeError(f"no connected start/goal at {altitude} m in {city.style} seed {city.seed}")


def city_disturb(city: simcity.City, share: float, seed: int) -> simdisturb.Disturbance:
    return simdisturb.disturb_city(city, share, seed=int(seed) * 7919 + 17)


# =====================================================================================================
# Observations and mapping methods
# =====================================================================================================


@dataclass
class Observation:
    """What the drone senses at one moment (only the parts the method asked for are filled)."""

    frame: int
    moment: int
    pose: tuple[float, float, float]
    """Drone ``(x, y, yaw)`` on the map (metres, radians)."""
    altitude: float
    world_T_camera: np.ndarray
    """float64 (4, 4) camera to world (OpenCV axes)."""
    intrinsics: np.ndarray
    """float32 (4,) fx, fy, cx, cy of ``rgb`` / ``depth``."""
    rgb: np.ndarray | None = None
    """uint8 (H, W, 3)."""
    depth: np.ndarray | None = None
    """float32 (H, W) true z-depth in metres, inf for sky."""
    kp_world: np.ndarray | None = None
    """float32 (M, 3) SLAM keypoints in the world (metres)."""
    kp_sigma: np.ndarray | None = None
    """float32 (M,) their uncertainty (metres)."""


class MappingMethod(abc.ABC):
    """Turns observations into a belief height map.

    ``needs`` names the inputs the runner must provide: any of ``"rgb"``, ``"depth"``, ``"keypoints"``.
    ``reset`` is called at the start of each episode; ``observe`` at every moment returns the changed
    cells as a bounding box ``(r0, r1, c0, c1)`` (or None when nothing changed), and ``belief`` is the
    current float32 (H, W) map (NaN unknown).
    """

    name: str = "?"
    needs: frozenset[str] = frozenset()

    @abc.abstractmethod
    def reset(self, episode: Episode) -> None: ...

    @property
    @abc.abstractmethod
    def belief(self) -> np.ndarray: ...

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (model sessions)."""


class TrueMapMethod(MappingMethod):
    """The upper bound: the belief is the true map from the start."""

    name = "true_map"

    def reset(self, episode: Episode) -> None:
        self._b = episode.true_map.copy()

    @property
    def belief(self) -> np.ndarray:
        return self._b


class PriorMethod(MappingMethod):
    """No mapping: the drone trusts its prior all the way."""

    name = "prior"

    def reset(self, episode: Episode) -> None:
        self._b = episode.prior.copy()

    @property
    def belief(self) -> np.ndarray:
        return self._b


def _changed_box(old: np.ndarray, new: np.ndarray) -> tuple[int, int, int, int] | None:
    diff = ~((old == new) | (np.isnan(old) & np.isnan(new)))
    if not diff.any():
        return None
    rows = np.flatnonzero(diff.any(axis=1))
    cols = np.flatnonzero(diff.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


@dataclass(frozen=True)
class DepthNoise:
    """Monocular-depth-like error on a z-depth image (metres).

    Modelled on what single-image depth networks get wrong: one unknown scale per frame (scale
    ambiguity), a smooth multiplicative error over the image, per-pixel noise, smeared depth edges
    ("flying pixels" between a facade and what is behind it) and a share of gross outliers.
    """

    scale_sigma: float = 0.12
    """Standard deviation of the per-frame log scale."""
    field_sigma: float = 0.12
    """Standard deviation of the smooth log-depth error field."""
    field_cells: int = 6
    """The smooth field is drawn on a ``field_cells x field_cells`` grid and upsampled."""
    pixel_sigma: float = 0.05
    """Standard deviation of the per-pixel log error."""
    edge_blur_px: float = 2.0
    """Gaussian blur (pixels) of log depth: smears depth discontinuities."""
    outlier_share: float = 0.02
    """Pixels whose depth is replaced by ``U(0.3, 3) x`` the true depth."""
    sky_m: float = 1000.0
    """Sky (inf) is predicted at this depth before the error (and mapped back to inf beyond half of it)."""

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        d = np.asarray(depth, dtype=np.float32)
        h, w = d.shape
        logd = np.log(np.clip(np.where(np.isfinite(d), d, self.sky_m), 0.05, self.sky_m)).astype(np.float32)
        if self.edge_blur_px > 0:
            logd = cv2.GaussianBlur(logd, (0, 0), self.edge_blur_px)
        field = rng.normal(0.0, self.field_sigma, (self.field_cells, self.field_cells)).astype(np.float32)
        field = cv2.resize(field, (w, h), interpolation=cv2.INTER_CUBIC)
        logd = logd + np.float32(rng.normal(0.0, self.scale_sigma)) + field
        logd = logd + rng.normal(0.0, self.pixel_sigma, (h, w)).astype(np.float32)
        out = np.exp(logd).astype(np.float32)
        n_out = int(self.outlier_share * h * w)
        if n_out:
            idx = rng.choice(h * w, n_out, replace=False)
            flat = out.reshape(-1)
            base = np.where(np.isfinite(d.reshape(-1)[idx]), d.reshape(-1)[idx], self.sky_m)
            flat[idx] = base * rng.uniform(0.3, 3.0, n_out).astype(np.float32)
        out[out > 0.5 * self.sky_m] = np.inf
        return out


class DepthProjection(MappingMethod):
    """Project a depth image into the height map (non-learned, "depth projection" of Table 3).

    Per moment, from the rays of every ``stride``-th pixel:

    * lower bounds ``L``: the highest hit point in each cell (a surface is at least that high there);
    * upper bounds ``U``: free-space carving: a ray that passed over a cell at height ``z`` without
      hitting anything says the column is lower than ``z`` (the lowest such ``z`` per cell; samples
      every ``res / 2`` along the ray, stopping ``res`` before its hit);
    * update ``h <- max(min(h, U), Lmax)``: evidence of an obstacle wins over carving, where ``Lmax`` is
      the highest hit of the cell over the episode, forgotten only after the cell was carved below it
      without a hit in ``clear_after`` moments (a ray grazing the free part of a partly built 2 m cell,
      or one outlier, must not erase a facade seen before).

    Hits farther than ``max_range_m`` are not used (the carving stops there too). With ``noise``, the
    depth image is first corrupted by :class:`DepthNoise`.
    """

    needs = frozenset({"depth"})

    def __init__(
        self,
        noise: DepthNoise | None = None,
        stride: int = 2,
        max_range_m: float | None = None,
        name: str | None = None,
        clear_after: int = 3,
    ) -> None:
        self.clear_after = int(clear_after)
        self.noise = noise
        self.stride = int(stride)
        self.max_range_m = max_range_m
        self.name = name or ("depth_noisy" if noise is not None else "depth_true")

    def reset(self, episode: Episode) -> None:
        self._b = episode.prior.copy()
        self._origin = episode.origin
        self._res = episode.res
        self._range = self.max_range_m or (10.0 if episode.indoor else 80.0)
        self._ceiling = episode.ceiling - 0.05 if episode.ceiling is not None else np.inf
        self._lmax = np.full(episode.prior.size, -np.inf)
        self._carves = np.zeros(episode.prior.size, np.int32)
        self._rng = _rng("depth-noise", episode.style, episode.city_seed, episode.seed, episode.altitude)

    @property
    def belief(self) -> np.ndarray:
        return self._b

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        assert obs.depth is not None
        depth = obs.depth if self.noise is None else self.noise.apply(obs.depth, self._rng)
        s = self.stride
        h, w = depth.shape
        fx, fy, cx, cy = (float(v) for v in obs.intrinsics)
        R = np.asarray(obs.world_T_camera, dtype=np.float64)[:3, :3]
        o = np.asarray(obs.world_T_camera, dtype=np.float64)[:3, 3]
        vv, uu = np.mgrid[s // 2 : h : s, s // 2 : w : s]
        k = np.stack([(uu.ravel() - cx) / fx, (vv.ravel() - cy) / fy, np.ones(uu.size)], axis=1)
        d = k @ R.T  # world direction per unit z-depth
        t = depth[vv.ravel(), uu.ravel()].astype(np.float64)
        dn = np.linalg.norm(d, axis=1)
        rng_m = np.where(np.isfinite(t), t * dn, np.inf)
        hit = np.isfinite(t) & (t > 0) & (rng_m <= self._range)
        H, W = self._b.shape
        L, U = ray_bounds(
            o, d, t, hit, rng_m, self._origin[0], self._origin[1], self._res, H, W, self._range, self._ceiling
        )
        # persistent lower bounds: a cell once hit keeps its highest hit until it has been seen free
        # (carved below it, with no hit) in `clear_after` moments; a single grazing ray through the free
        # part of a partly built cell must not erase a facade seen before
        hit = np.isfinite(L)
        self._lmax = np.where(hit, np.maximum(self._lmax, L), self._lmax)
        self._carves[hit] = 0
        carved = ~hit & np.isfinite(U) & (U < self._lmax - 0.5)
        self._carves[carved] += 1
        clear = self._carves >= self.clear_after
        self._lmax[clear] = -np.inf
        self._carves[clear] = 0
        b = self._b.reshape(-1)
        old = self._b.copy()
        known = np.isfinite(b)
        upd = np.where(known, np.minimum(b, U), b)
        low = self._lmax
        upd = np.where(np.isfinite(low), np.where(np.isfinite(upd), np.maximum(upd, low), low), upd)
        self._b = upd.reshape(H, W).astype(np.float32)
        return _changed_box(old, self._b)


class KeypointFusion(MappingMethod):
    """The non-learned fusion: each cell holding SLAM keypoints takes their median height (>= 0).

    The same rule as the Table 2 baseline (``pipeline.evaluate.keypoint_raster``), written on the
    global grid. With ``carve_sigma`` (the ``kp_carve`` row) the map is first carved with the rays from
    the camera to the keypoints (:func:`services.mapper.raycast.keypoint_carve`), as the mapper does.
    """

    needs = frozenset({"keypoints"})

    def __init__(self, carve_sigma: float | None = None) -> None:
        self.carve_sigma = carve_sigma
        self.name = "kp_fusion" if carve_sigma is None else "kp_carve"

    def reset(self, episode: Episode) -> None:
        self._b = episode.prior.copy()
        self._origin = episode.origin
        self._res = episode.res
        self._free = FreeSpace.for_map(self._b.shape, self._origin, self._res)

    @property
    def belief(self) -> np.ndarray:
        return self._b

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        if obs.kp_world is None or len(obs.kp_world) == 0:
            return None
        p = np.asarray(obs.kp_world, dtype=np.float64)
        H, W = self._b.shape
        c = np.floor((p[:, 0] - self._origin[0]) / self._res).astype(np.int64)
        r = np.floor((p[:, 1] - self._origin[1]) / self._res).astype(np.int64)
        ok = (r >= 0) & (r < H) & (c >= 0) & (c < W) & np.isfinite(p[:, 2])
        if not ok.any():
            return None
        flat = r[ok] * W + c[ok]
        z = p[ok, 2]
        old = self._b.copy()
        if self.carve_sigma is not None:
            camera = np.asarray(obs.world_T_camera, dtype=np.float64)[:3, 3]
            box = self._free.add(camera, p, obs.kp_sigma, self.carve_sigma)
            if box is not None:
                r0, r1, c0, c1 = box
                np.minimum(self._b[r0:r1, c0:c1], self._free.bound(box), out=self._b[r0:r1, c0:c1])
        b = self._b.reshape(-1)
        for cell in np.unique(flat):
            b[cell] = max(float(np.median(z[flat == cell])), 0.0)
        return _changed_box(old, self._b)


def onnx_uses_depth(path: str | Path) -> bool:
    """Whether an exported VGF-Net ONNX model takes a ``depth`` input."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return any(i.name == "depth" for i in sess.get_inputs())


def find_model(models_dir: str | Path = "models", depth: bool = False) -> Path | None:
    """The shipped ONNX model in ``models_dir`` taking depth (RGB-D) or not (RGB); None if absent.

    Among several, the name that mentions ``rgbd`` (for depth) or not is preferred, then the newest.
    """
    root = Path(models_dir)
    if not root.is_dir():
        return None
    found = []
    for p in sorted(root.glob("*.onnx")):
        try:
            if onnx_uses_depth(p) == depth:
                found.append(p)
        except Exception as e:  # a broken file is not a model
            log.warning("cannot read %s: %s", p, e)
    if not found:
        return None
    found.sort(key=lambda p: (("rgbd" in p.name.lower()) != depth, -p.stat().st_mtime))
    return found[0]


class VgfMethod(MappingMethod):
    """VGF-Net through the mapper's own fusion core (:class:`services.mapper.fusion.Fuser`).

    Args:
        onnx_path: the exported model, run with onnxruntime (loaded once, reused across episodes);
        backend: or any :class:`services.mapper.backends.Backend` (tests, the torch fallback);
        cell: window cell size in metres (default: the map resolution); the window has the model's
            ``W`` cells (20 when the backend does not say).
    """

    def __init__(
        self,
        onnx_path: str | Path | None = None,
        threads: int = 1,
        cell: float | None = None,
        name: str | None = None,
        backend=None,
        fusion: dict | None = None,
    ) -> None:
        if backend is None:
            from services.mapper.backends import OrtBackend

            if onnx_path is None:
                raise ValueError("VgfMethod needs an ONNX file or a backend")
            backend = OrtBackend(Path(onnx_path), threads=threads)
        self.path = Path(onnx_path) if onnx_path is not None else None
        self.backend = backend
        self.name = name or ("vgf_rgbd" if backend.uses_depth else "vgf_rgb")
        self.needs = frozenset({"rgb", "keypoints", *(("depth",) if backend.uses_depth else ())})
        self.cell = cell
        self.fusion = dict(fusion or {})
        """Overrides of :class:`services.mapper.fusion.FusionParams` (``blend``, ``kp_floor``, ...)."""

    def reset(self, episode: Episode) -> None:
        from services.mapper.fusion import Fuser, FusionParams, GridMap

        spec = WindowSpec(size=self.backend.window or 20, cell=self.cell or episode.res)
        gmap = GridMap.from_prior(episode.prior, episode.origin, episode.res)
        self.fuser = Fuser(
            gmap,
            FusionParams(window=spec, **self.fusion),
            n_keypoints=self.backend.n_keypoints or 50,
            uses_depth=self.backend.uses_depth,
        )

    @property
    def belief(self) -> np.ndarray:
        return self.fuser.map.heights

    def observe(self, obs: Observation) -> tuple[int, int, int, int] | None:
        assert obs.rgb is not None
        view = CameraView(obs.world_T_camera, tuple(obs.intrinsics), obs.rgb.shape[1], obs.rgb.shape[0])
        res = self.fuser.step(
            self.backend, obs.pose, obs.rgb, obs.kp_world, obs.kp_sigma, obs.depth, view=view
        )
        t = res.tile
        if t is None:
            return None
        return t.r0, t.r0 + t.heights.shape[0], t.c0, t.c0 + t.heights.shape[1]

    def close(self) -> None:
        self.backend.close()


def make_method(
    name: str,
    models_dir: str | Path = "models",
    model: str | Path | None = None,
    threads: int = 1,
    fusion: dict | None = None,
) -> MappingMethod:
    """Build a method of :data:`METHODS` by name. ``vgf_*`` need an ONNX file (``model`` or found in
    ``models_dir``); a missing model raises ``FileNotFoundError``; ``fusion`` overrides their
    :class:`services.mapper.fusion.FusionParams` (default: the mapper's)."""
    if name == "true_map":
        return TrueMapMethod()
    if name == "prior":
        return PriorMethod()
    if name == "depth_true":
        return DepthProjection()
    if name == "depth_noisy":
        return DepthProjection(DepthNoise())
    if name == "kp_fusion":
        return KeypointFusion()
    if name == "kp_carve":
        from services.mapper.fusion import FusionParams

        return KeypointFusion(carve_sigma=FusionParams().carve_sigma)
    if name in LEARNED:
        path = Path(model) if model else find_model(models_dir, depth=name == "vgf_rgbd")
        if path is None or not path.is_file():
            raise FileNotFoundError(
                f"{name}: no {'RGB-D' if name == 'vgf_rgbd' else 'RGB'} ONNX model in {models_dir}"
            )
        return VgfMethod(path, threads=threads, name=name, fusion=fusion)
    raise ValueError(f"unknown mapping method {name!r}; choose one of {METHODS}")


# =====================================================================================================
# Keypoints
# =====================================================================================================


@dataclass(frozen=True)
class SimKeypoints:
    """Simulated SLAM keypoints: true surface points seen in the image, with triangulation-like error.

    Triangulation from a moving camera is worst along the viewing ray and grows with the square of the
    range: the error along the ray has the standard deviation ``sigma_a + sigma_b * range**2`` (metres).
    Points are drawn at random among the pixels whose hit lies inside the local window ahead.
    """

    n: int = 50
    sigma_a: float = 0.3
    """Range-independent error (metres); 0.3 outdoors, 0.02 indoors."""
    sigma_b: float = 0.0015
    """Range-squared error factor (1/metres); 0.0015 outdoors (2.7 m at 40 m), 0.01 indoors."""
    stride: int = 4
    ceiling: float = np.inf
    """Points at or above this height (an indoor ceiling) are not part of the 2.5D map: dropped."""

    @classmethod
    def indoor(cls, ceiling: float | None) -> SimKeypoints:
        return cls(sigma_a=0.02, sigma_b=0.01, ceiling=(ceiling - 0.05) if ceiling is not None else np.inf)

    def sample(self, obs: Observation, depth: np.ndarray, spec: WindowSpec, rng: np.random.Generator):
        """``(points float32 (M, 3) world metres, sigma float32 (M,) metres)``, M <= n."""
        s = self.stride
        h, w = depth.shape
        fx, fy, cx, cy = (float(v) for v in obs.intrinsics)
        T = np.asarray(obs.world_T_camera, dtype=np.float64)
        vv, uu = np.mgrid[s // 2 : h : s, s // 2 : w : s]
        k = np.stack([(uu.ravel() - cx) / fx, (vv.ravel() - cy) / fy, np.ones(uu.size)], axis=1)
        d = k @ T[:3, :3].T
        t = depth[vv.ravel(), uu.ravel()].astype(np.float64)
        fin = np.isfinite(t) & (t > 0)
        d, t = d[fin], t[fin]
        P = T[:3, 3][None] + t[:, None] * d
        uvh = world_to_window(P, obs.pose[:2], obs.pose[2], spec)
        inside = (uvh[:, 0] >= 0) & (uvh[:, 0] < spec.size) & (uvh[:, 1] >= 0) & (uvh[:, 1] < spec.size)
        inside &= P[:, 2] < self.ceiling
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        idx = rng.choice(idx, min(self.n, idx.size), replace=False)
        dn = np.linalg.norm(d[idx], axis=1)
        rng_m = t[idx] * dn
        sig = self.sigma_a + self.sigma_b * rng_m**2
        noisy = rng_m + rng.normal(0.0, 1.0, idx.size) * sig
        P = T[:3, 3][None] + (noisy / dn)[:, None] * d[idx]
        return P.astype(np.float32), sig.astype(np.float32)


# =====================================================================================================
# The runner
# =====================================================================================================


@dataclass(frozen=True)
class RunConfig:
    """How an episode is flown."""

    sub: int = 8
    """Frames per moment (the mapping method and the planner run once per moment)."""
    budget_factor: float = 2.5
    """Step budget: this many times the frames of the true shortest path, plus ``budget_slack``."""
    budget_slack: int = 200
    no_path_patience: int = 12
    """Moments in a row without a path (hovering, turning) before the episode ends as ``no_path``."""
    image_size: int = 224
    hfov_deg: float = render.DEFAULT_HFOV_DEG
    keypoints: str = "sim"
    """``sim``: :class:`SimKeypoints` from the true depth; ``slam``: :class:`services.slam.core.SlamCore`
    on every frame (renders every frame: several times slower)."""
    pitch_deg: float | None = None
    """Camera pitch below the horizon; default 30 outdoors, 5 indoors."""
    turn_moment_deg: float = 30.0
    """Also take a moment when the heading turned this much since the last one (the drone looks before it
    flies into a new direction); 0 = only every ``sub`` frames."""
    record: bool = False
    """Keep the planned paths of every moment in the result (for pictures)."""

    def __post_init__(self) -> None:
        if self.sub < 1:
            raise ValueError(f"RunConfig.sub must be >= 1, got {self.sub}")
        if self.keypoints not in ("sim", "slam"):
            raise ValueError(f"RunConfig.keypoints must be 'sim' or 'slam', got {self.keypoints!r}")


@dataclass
class EpisodeResult:
    method: str
    style: str
    altitude: float
    seed: int
    outcome: str
    reason: str
    frames: int
    moments: int
    flown_m: float
    shortest_m: float
    map_l1_m: float
    """Mean |belief - true| over the cells near the flown track at the end (metres)."""
    prior_l1_m: float
    """The same for the prior (what the method started from)."""
    wall_s: float
    trajectory: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 3)))
    """float64 (F, 3): x, y, yaw of every frame."""
    plans: list = field(repr=False, default_factory=list)
    """Planned waypoints (K, 3) of each moment, when ``RunConfig.record``."""
    belief: np.ndarray | None = field(repr=False, default=None)

    def row(self) -> dict:
        return {
            "method": self.method,
            "style": self.style,
            "altitude": self.altitude,
            "seed": self.seed,
            "outcome": self.outcome,
            "reason": self.reason,
            "frames": self.frames,
            "flown_m": self.flown_m,
            "shortest_m": self.shortest_m,
            "map_l1_m": self.map_l1_m,
            "prior_l1_m": self.prior_l1_m,
        }


def _cells_near(track_xy: np.ndarray, shape, origin, res, radius_m: float) -> np.ndarray:
    mask = np.zeros(shape, bool)
    if len(track_xy) == 0:
        return mask
    c = np.floor((track_xy[:, 0] - origin[0]) / res).astype(int)
    r = np.floor((track_xy[:, 1] - origin[1]) / res).astype(int)
    ok = (r >= 0) & (r < shape[0]) & (c >= 0) & (c < shape[1])
    mask[r[ok], c[ok]] = True
    k = max(int(round(radius_m / res)), 0)
    if k:
        mask = ndimage.binary_dilation(mask, iterations=k)
    return mask


def _l1(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    if not mask.any():
        return 0.0
    d = np.abs(np.nan_to_num(a[mask], nan=0.0) - b[mask])
    return float(d.mean())


class Sensor:
    """Renders what the drone sees and makes the keypoints, for one episode."""

    def __init__(self, city: simcity.City, episode: Episode, cfg: RunConfig, spec: WindowSpec) -> None:
        self.city = city
        self.cfg = cfg
        self.spec = spec
        self.intr = render.camera_intrinsics(cfg.image_size, cfg.image_size, cfg.hfov_deg)
        self.rng = _rng("keypoints", episode.style, episode.city_seed, episode.seed, episode.altitude)
        self.simkp = SimKeypoints.indoor(episode.ceiling) if episode.indoor else SimKeypoints()
        self._slam = None
        if cfg.keypoints == "slam":
            from services.slam.config import TrackerConfig
            from services.slam.core import SlamCore

            self._slam = SlamCore(TrackerConfig(window=spec))
        self._last_kp: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def every_frame(self) -> bool:
        """SLAM runs on every frame (so every frame is rendered)."""
        return self._slam is not None

    def frame(self, T: np.ndarray, pose, needs: frozenset) -> tuple[np.ndarray | None, np.ndarray]:
        """``(rgb or None, depth)`` of one view; RGB is shaded only when needed (SLAM or ``rgb``)."""
        n = self.cfg.image_size
        if "rgb" in needs or self._slam is not None:
            rgb, depth = render.render(self.city, T, self.intr, n, n)
        else:
            t = render.cast(self.city, T, self.intr, n, n)[0]
            rgb, depth = None, t.astype(np.float32).reshape(n, n)
        if self._slam is not None and "keypoints" in needs:
            ks = self._slam.process(rgb, self.intr, T, pose)
            self._last_kp = (ks.world[ks.valid], ks.sigma[ks.valid])
        return rgb, depth

    def observe(self, obs: Observation, needs: frozenset, rendered=None) -> Observation:
        """Fill ``obs`` with what ``needs`` names (renders unless ``rendered`` is given)."""
        if not needs:
            return obs
        rgb, depth = rendered if rendered is not None else self.frame(obs.world_T_camera, obs.pose, needs)
        if "rgb" in needs:
            obs.rgb = rgb
        if "depth" in needs:
            obs.depth = depth
        if "keypoints" in needs:
            if self._slam is not None:
                obs.kp_world, obs.kp_sigma = self._last_kp if self._last_kp is not None else (None, None)
            else:
                obs.kp_world, obs.kp_sigma = self.simkp.sample(obs, depth, self.spec, self.rng)
        return obs


def first_blocked(
    blocked: np.ndarray,
    origin: tuple[float, float],
    res: float,
    a: tuple[float, float],
    b: tuple[float, float],
) -> tuple[int, int] | None:
    """The first cell ``(r, c)`` on the straight move from ``a`` to ``b`` (world metres, sampled every
    ``res / 4``, ``a`` itself excluded) that is ``blocked`` or off the map; None when the move is free."""
    H, W = blocked.shape
    seg = math.hypot(b[0] - a[0], b[1] - a[1])
    n_chk = max(int(math.ceil(seg / (res / 4.0))), 1)
    for i in range(1, n_chk + 1):
        f = i / n_chk
        r = int(math.floor((a[1] + f * (b[1] - a[1]) - origin[1]) / res))
        c = int(math.floor((a[0] + f * (b[0] - a[0]) - origin[0]) / res))
        if not (0 <= r < H and 0 <= c < W) or blocked[r, c]:
            return r, c
    return None


def run_episode(
    city: simcity.City,
    episode: Episode,
    method: MappingMethod,
    cfg: RunConfig | None = None,
    kin: Kinematics | None = None,
) -> EpisodeResult:
    """Fly ``episode`` with ``method`` (see the module docstring for the outcomes)."""
    cfg = cfg or RunConfig()
    t_start = time.perf_counter()
    if kin is None:
        pitch = cfg.pitch_deg if cfg.pitch_deg is not None else (5.0 if episode.indoor else 30.0)
        kin = (Kinematics.indoor if episode.indoor else Kinematics.outdoor)(pitch=math.radians(pitch))
    res, (x0, y0) = episode.res, episode.origin
    method.reset(episode)
    spec = getattr(getattr(method, "fuser", None), "params", None)
    spec = spec.window if spec is not None else WindowSpec(20, res)
    sensor = Sensor(city, episode, cfg, spec)
    needs = frozenset(method.needs)
    planner = PlannerCore(episode.costmap)
    planner.set_map(map_msg(x0, y0, res, method.belief, version=0))
    planner.set_goal(*episode.goal)
    blocked = episode.blocked_true()
    H, W = blocked.shape
    goal_cell = episode.cell(*episode.goal)
    gx, gy = episode.goal
    body = Body(
        episode.start[0],
        episode.start[1],
        episode.altitude,
        yaw=math.atan2(gy - episode.start[1], gx - episode.start[0]),
    )
    follower = PathFollower(kin)
    budget = int(cfg.budget_factor * episode.shortest_m / kin.step_m) + cfg.budget_slack
    traj = [body.pose()]
    plans: list[np.ndarray] = []
    flown = 0.0
    outcome, reason = "timeout", f"step budget of {budget} frames ran out"
    no_path_run = 0
    version = 0
    have_path = False
    moments = 0
    frame = 0
    last_moment, last_yaw = 0, body.yaw
    for frame in range(budget + 1):
        rendered = None
        if sensor.every_frame and needs:
            rendered = sensor.frame(body.camera(kin), body.pose(), needs)
        turned = cfg.turn_moment_deg > 0 and abs(wrap_angle(body.yaw - last_yaw)) > math.radians(
            cfg.turn_moment_deg
        )
        if frame - last_moment >= cfg.sub or frame == 0 or turned:
            # one moment: observe, update the belief, repair the plan
            last_moment, last_yaw = frame, body.yaw
            moments += 1
            obs = Observation(
                frame=frame,
                moment=moments - 1,
                pose=body.pose(),
                altitude=episode.altitude,
                world_T_camera=body.camera(kin),
                intrinsics=sensor.intr,
            )
            box = method.observe(sensor.observe(obs, needs, rendered)) if needs else method.observe(obs)
            if box is not None:
                r0, r1, c0, c1 = box
                version += 1
                planner.apply_tile(
                    map_tile(x0, y0, res, (H, W), r0, c0, method.belief[r0:r1, c0:c1], version)
                )
            planner.set_pose(body.x, body.y)
            plan = planner.plan()  # escapes when the belief blocks the drone's cell (CostmapConfig.escape_m)
            if plan is not None and plan.status == "ok":
                if plan.changed or not have_path:
                    follower.set_path(plan.waypoints, body)
                have_path = True
                no_path_run = 0
                if cfg.record:
                    plans.append(plan.waypoints.copy())
            else:
                have_path = False
                follower.clear()
                no_path_run += 1
                if not needs or no_path_run >= cfg.no_path_patience:
                    outcome, reason = "no_path", plan.reason if plan is not None else "no plan"
                    break
        if frame == budget:
            break
        # one frame of flight
        px, py = body.x, body.y
        if have_path and not follower.done:
            flown += follower.step(body)
        elif not have_path:
            follower.scan(body)
        traj.append(body.pose())
        hit = first_blocked(blocked, (x0, y0), res, (px, py), (body.x, body.y))
        if hit is not None:
            r, c = hit
            outcome = "collision"
            hh = float(episode.true_map[min(max(r, 0), H - 1), min(max(c, 0), W - 1)])
            reason = f"entered cell ({r}, {c}) with true height {hh:.1f} m"
            break
        if episode.cell(body.x, body.y) == goal_cell:
            outcome, reason = "success", ""
            break
        if have_path and follower.done:
            have_path = False  # path ended away from the goal cell: wait for the next plan
    traj_a = np.asarray(traj)
    near = _cells_near(traj_a[:, :2], (H, W), (x0, y0), res, spec.size * spec.cell)
    belief = np.asarray(method.belief, np.float32)
    return EpisodeResult(
        method=method.name,
        style=episode.style,
        altitude=episode.altitude,
        seed=episode.seed,
        outcome=outcome,
        reason=reason,
        frames=frame,
        moments=moments,
        flown_m=flown,
        shortest_m=episode.shortest_m,
        map_l1_m=_l1(belief, episode.true_map, near),
        prior_l1_m=_l1(episode.prior, episode.true_map, near),
        wall_s=time.perf_counter() - t_start,
        trajectory=traj_a,
        plans=plans,
        belief=belief.copy() if cfg.record else None,
    )


__all__ = [
    "METHODS",
    "OUTCOMES",
    "DepthNoise",
    "DepthProjection",
    "Episode",
    "EpisodeError",
    "EpisodeResult",
    "KeypointFusion",
    "map_msg",
    "map_tile",
    "MappingMethod",
    "Observation",
    "PriorMethod",
    "RunConfig",
    "SimKeypoints",
    "TrueMapMethod",
    "VgfMethod",
    "find_model",
    "first_blocked",
    "make_episode",
    "make_method",
    "run_episode",
    "wrap_angle",
]
