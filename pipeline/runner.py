"""The in-process runner: one navigation episode flown with one mapping method, moment by moment.

At every moment (every ``sub`` frames) the mapping method (:mod:`pipeline.methods`) updates the belief
from what the drone observes (:class:`pipeline.keypoints.Sensor`), the planner
(:class:`services.planner.core.PlannerCore`, D* Lite) repairs its plan on the changed cells, and the
drone (:mod:`sim.kinematics`) follows the new path one frame at a time.

Outcomes, counted apart:

* ``success``: the drone reaches the goal cell within the step budget without a collision;
* ``collision``: it entered a cell whose TRUE height plus the safety clearance reaches the flight
  altitude (the planner's obstacle rule without the radius inflation);
* ``timeout``: the step budget (``budget_factor`` times the true shortest path, plus a slack) ran out;
* ``no_path``: the planner found no path on the belief for ``no_path_patience`` moments in a row (the
  drone hovers and turns on the spot meanwhile, so a mapping method may still find a way).

A method that refuses the episode's map resolution (a learned one on a map its window cannot be cut
from: :class:`common.window.UnsupportedResolution`, outside :data:`common.window.MAP_RES_RANGE`) is not
flown: its result is ``skipped`` with the refusal as the reason (left out of the tables, as episodes
that could not be made are). The window the keypoints are drawn in and the map error is measured over
is the method's (the model's 2 m cells, whatever the map's cell) or else, for the non-learned methods,
:data:`common.window.DEFAULT_WINDOW`'s size in the map's own cells.

Moments come every ``sub`` frames (4 m at 5 m/s and 10 Hz, as in the training data) and also whenever
the heading turned by more than ``turn_moment_deg`` since the last one; the drone turns on the spot
before it flies off at a sharp corner (:class:`sim.kinematics.Kinematics`), so it never flies into a
direction its camera has not looked at. The runner gives a method only the inputs it declares in
``needs``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import ndimage

from common.window import DEFAULT_WINDOW, UnsupportedResolution, WindowSpec
from pipeline.episodes import Episode, Observation, map_msg, map_tile
from pipeline.keypoints import Sensor
from pipeline.methods import MappingMethod
from services.planner.core import PlannerCore
from sim import city as simcity
from sim import render
from sim.kinematics import Body, Kinematics, PathFollower, wrap_angle

OUTCOMES = ("success", "collision", "timeout", "no_path")
"""What an episode can end with (the module docstring)."""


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
    keypoints: Literal["sim", "slam"] = "sim"
    """``sim``: :class:`pipeline.keypoints.SimKeypoints` from the true depth; ``slam``:
    :class:`services.slam.core.SlamCore` on every frame (renders every frame: several times slower)."""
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


def cells_near(
    track_xy: np.ndarray, shape: tuple[int, int], origin: tuple[float, float], res: float, radius_m: float
) -> np.ndarray:
    """bool ``shape``: the cells within ``radius_m`` of a track (float (N, 2) world metres; a grid with
    cells of ``res`` metres from ``origin``)."""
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


def masked_l1(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Mean ``|a - b|`` over ``mask`` (metres; NaN in ``a`` counts as 0 m; 0 for an empty mask)."""
    if not mask.any():
        return 0.0
    d = np.abs(np.nan_to_num(a[mask], nan=0.0) - b[mask])
    return float(d.mean())


def track_l1(
    grid: np.ndarray,
    truth: np.ndarray,
    track_xy: np.ndarray,
    origin: tuple[float, float],
    res: float,
    radius_m: float,
) -> float:
    """Mean ``|grid - truth|`` (metres) over the cells within ``radius_m`` of the track (float (N, 2) x, y
    or (N, 3) x, y, yaw, world metres): the map error near a flown track, as :func:`run_episode` reports
    it, for the live runs and the demo."""
    xy = np.asarray(track_xy, np.float64)
    xy = xy.reshape(0, 2) if xy.size == 0 else xy[:, :2]
    mask = cells_near(xy, truth.shape, origin, res, radius_m)
    return masked_l1(np.asarray(grid, np.float32), truth, mask)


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


def _refused(episode: Episode, method: MappingMethod, reason: str, t_start: float) -> EpisodeResult:
    """The ``skipped`` result of a method that refused the episode (not flown, no map error)."""
    return EpisodeResult(
        method=method.name,
        style=episode.style,
        altitude=episode.altitude,
        seed=episode.seed,
        outcome="skipped",
        reason=reason,
        frames=0,
        moments=0,
        flown_m=0.0,
        shortest_m=episode.shortest_m,
        map_l1_m=float("nan"),
        prior_l1_m=float("nan"),
        wall_s=time.perf_counter() - t_start,
    )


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
    try:
        method.reset(episode)
    except UnsupportedResolution as e:
        return _refused(episode, method, str(e), t_start)
    spec = getattr(getattr(method, "fuser", None), "params", None)
    # a learned method's window is the model's (2 m cells); the non-learned ones draw their keypoints
    # and measure the map error over a window of the model's size in the map's own cells (5 m indoors)
    spec = spec.window if spec is not None else WindowSpec(DEFAULT_WINDOW.size, res)
    sensor = Sensor(city, episode, spec, cfg.image_size, cfg.hfov_deg, cfg.keypoints)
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
    near = cells_near(traj_a[:, :2], (H, W), (x0, y0), res, spec.size * spec.cell)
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
        map_l1_m=masked_l1(belief, episode.true_map, near),
        prior_l1_m=masked_l1(episode.prior, episode.true_map, near),
        wall_s=time.perf_counter() - t_start,
        trajectory=traj_a,
        plans=plans,
        belief=belief.copy() if cfg.record else None,
    )


__all__ = [
    "OUTCOMES",
    "EpisodeResult",
    "RunConfig",
    "cells_near",
    "first_blocked",
    "masked_l1",
    "run_episode",
    "track_l1",
]
