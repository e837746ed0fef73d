"""Navigation episodes: the problem a drone flies, from a start to a goal on a map it corrects as it goes.

An episode (paper, Table 3) is a city (:mod:`sim.city`), its true navigation map, a rough prior made
with the paper's disturbances (:mod:`sim.disturb`), and a start and a goal at a flight altitude
(10-30 m outdoors, 0.5 m indoors), both in free space in the true map *and* in the prior (an operator
picks them on the map they have), connected in the true map, and (by default) connected in the prior
too: a mission starts only when the map the drone has shows a way. The drone starts with the prior as
its belief.

The rest of the in-process loop sits on top of this module: what the drone senses at a moment is an
:class:`Observation` (filled by :class:`pipeline.keypoints.Sensor`), a mapping method
(:mod:`pipeline.methods`) turns observations into a belief, and :func:`pipeline.runner.run_episode`
flies an episode with a method (outcomes, moments, the step budget). No Zenoh here: the live closed
loop over Zenoh is :mod:`pipeline.live`, :mod:`pipeline.demo` and the integration tests.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from proto import HeightMap, HeightMapTile
from services.planner.core import PlannerCore
from services.planner.costmap import CostmapConfig, build_weights
from sim import city as simcity
from sim import disturb as simdisturb

OUTDOOR_DIST_M = (120.0, 240.0)
"""Straight-line start-goal distance outdoors (metres)."""
INDOOR_DIST_M = (8.0, 20.0)
BORDER_M = {False: 40.0, True: 1.5}
"""Start and goal stay this far from the map border (outdoor, indoor)."""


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


def rng_for(*parts) -> np.random.Generator:
    """A generator seeded by ``parts`` (their text's CRC32s): the same parts, the same draws."""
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
    disturb_scale: str = "paper",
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
        dist = city_disturb(city, disturb_share, seed, disturb_scale)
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
    rng = rng_for("episode", city.style, city.seed, seed, altitude)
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


def city_disturb(city: simcity.City, share: float, seed: int, scale: str = "paper") -> simdisturb.Disturbance:
    """The episode's prior: :func:`sim.disturb.disturb_city` (``scale``: the paper's fixed rule or one
    scaled to the city, :data:`sim.disturb.SCALES`)."""
    return simdisturb.disturb_city(city, share, seed=int(seed) * 7919 + 17, scale=scale)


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


__all__ = [
    "Episode",
    "EpisodeError",
    "Observation",
    "city_disturb",
    "costmap_for",
    "make_episode",
    "map_msg",
    "map_tile",
    "rng_for",
]
