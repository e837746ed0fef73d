"""Mission flights: training flights that look like navigation episodes, obstacles ahead included.

The street flights of :mod:`sim.flight` follow the street graph and are accepted only when every frame
keeps clear of the buildings, so the cells straight ahead of the drone are almost always free. A
navigation episode (:mod:`pipeline.episodes`) is different: the drone flies the path its planner found on
the rough prior, over blocks and diagonally across the grid, and whenever the prior lacks a building
(deleted, shrunk, moved or lowered) that path leads straight into it. A model trained only on street
flights has never seen a wall in front of the drone, and keeps the prior's free cells there.

A mission flight is flown like an episode with the ``prior`` method: a start and a goal drawn by
:func:`pipeline.episodes.make_episode` on the sequence's own prior, the D* Lite path on that prior, the
drone kinematics of the episodes (:class:`sim.kinematics.Kinematics`, :class:`sim.kinematics.PathFollower`,
turning on the spot at sharp corners), no replanning. The flight ends before the first frame that
would enter a cell the true map blocks (the episodes' collision rule). With ``approach_share``
probability a sequence is the stretch that ends just before that collision (the drone flies up to
an obstacle it was not told about); otherwise it is a random stretch of the flight.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from pipeline.episodes import EpisodeError, make_episode, map_msg
from pipeline.runner import first_blocked
from services.planner.core import PlannerCore
from sim.city import City
from sim.flight import (
    FPS,
    INDOOR_ALTITUDE,
    INDOOR_PITCH_DEG,
    OUTDOOR_ALTITUDE,
    OUTDOOR_PITCH_DEG,
    SUB,
    Flight,
    FlightError,
)
from sim.kinematics import Body, Kinematics, PathFollower


def mission_flight(
    city: City,
    prior: np.ndarray,
    seed: int,
    n_frames: int,
    sub: int = SUB,
    fps: float = FPS,
    altitude: float | None = None,
    pitch_deg: float | None = None,
    approach_share: float = 0.7,
    max_tries: int = 12,
) -> Flight:
    """A flight of ``n_frames`` frames along the path planned on ``prior`` (deterministic in the args).

    Args:
        prior: float32 (H, W) the map the drone plans on (the city's navigation grid).
        altitude: metres (default uniform 10-30 outdoors, 0.5 m indoors).
        pitch_deg: camera pitch below the horizon (default uniform 20-40 outdoors, 0-10 indoors).
        approach_share: probability of taking the stretch that ends just before a collision, when the
            flight has one.

    Raises:
        FlightError: no mission of ``n_frames`` free frames found in ``max_tries`` draws.
    """
    rng = np.random.default_rng(
        [int(seed) & 0xFFFFFFFF, zlib.crc32(city.style.encode()), int(city.seed) & 0xFFFFFFFF, 0x3155]
    )
    indoor = city.indoor
    pitch_rng = INDOOR_PITCH_DEG if indoor else OUTDOOR_PITCH_DEG
    for _ in range(max_tries):
        alt_rng = INDOOR_ALTITUDE if indoor else OUTDOOR_ALTITUDE
        alt = float(rng.uniform(*alt_rng)) if altitude is None else float(altitude)
        pitch = math.radians(float(rng.uniform(*pitch_rng)) if pitch_deg is None else float(pitch_deg))
        try:
            ep = make_episode(city, int(rng.integers(1 << 30)), alt, prior=prior, tries=60)
        except EpisodeError:
            continue
        kin = (Kinematics.indoor if indoor else Kinematics.outdoor)(pitch=pitch)
        planner = PlannerCore(ep.costmap)
        planner.set_map(map_msg(ep.origin[0], ep.origin[1], ep.res, ep.prior))
        planner.set_goal(*ep.goal)
        planner.set_pose(*ep.start)
        plan = planner.plan()
        if plan is None or plan.status != "ok":
            continue
        body = Body(
            ep.start[0], ep.start[1], alt, yaw=math.atan2(ep.goal[1] - ep.start[1], ep.goal[0] - ep.start[0])
        )
        follower = PathFollower(kin)
        follower.set_path(plan.waypoints, body)
        blocked = ep.blocked_true()
        poses = [body.pose()]
        collided = False
        limit = int(3 * ep.shortest_m / kin.step_m) + 100
        while not follower.done and len(poses) < limit:
            px, py = body.x, body.y
            follower.step(body)
            if first_blocked(blocked, ep.origin, ep.res, (px, py), (body.x, body.y)) is not None:
                collided = True
                break
            poses.append(body.pose())
        F = len(poses)
        if F < n_frames:
            continue
        if collided and rng.random() < approach_share:
            end = F - int(rng.integers(0, sub))
            end = max(end, n_frames)
        else:
            end = int(rng.integers(n_frames, F + 1))
        drone = np.asarray(poses[end - n_frames : end], dtype=np.float64)
        frame_poses = np.stack([Body(x, y, alt, a).camera(kin) for x, y, a in drone])
        return Flight(
            drone_poses=drone, frame_poses=frame_poses, altitude=float(alt), pitch=pitch, fps=fps, sub=sub
        )
    raise FlightError(
        f"no mission flight of {n_frames} frames in {city.style} seed {city.seed} after {max_tries} tries"
    )


__all__ = ["mission_flight"]
