"""The simulated drone's kinematics: a body that follows a planned path (pure logic, no transport).

A multirotor moves at a set speed in the horizontal plane at a fixed flight altitude, one frame per
step (``speed / fps`` metres); it turns towards the next waypoint at a bounded yaw rate and turns on
the spot while the heading error is large, so that the camera (mounted on the body, looking along
the heading, pitched down) sees where the drone is going. The navigation episodes
(:mod:`pipeline.runner`) and the live client (:mod:`pipeline.drone`) use the same code.

Path following: the planner's waypoints are cell centres of an 8-connected path without corner
cutting, the drone's cell first. The drone flies straight from where it is to the next waypoint's
centre; a straight segment from any point of a cell to the centre of a neighbour stays inside the
2 x 2 block of cells that the planner checked, so following never leaves the planned cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.render import camera_pose


def wrap_angle(a: float) -> float:
    """Angle in radians wrapped to ``[-pi, pi)``."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Kinematics:
    """How the drone moves and where its camera looks."""

    speed: float = 5.0
    """Horizontal speed, metres per second (5 m/s outdoors, 0.8 m/s indoors)."""
    fps: float = 10.0
    """Frames (and kinematic steps) per second."""
    max_yaw_rate: float = math.radians(90.0)
    """Largest turn rate, radians per second."""
    turn_in_place: float = math.radians(30.0)
    """Heading error (radians) above which the drone stops and turns before it flies on; below the
    camera's half field of view (45 degrees), so the drone only flies where its camera looks."""
    pitch: float = math.radians(30.0)
    """Camera pitch below the horizon, radians."""
    camera_up: float = 0.0
    """Height of the camera above the body's reference point, metres."""

    def __post_init__(self) -> None:
        for name in ("speed", "fps", "max_yaw_rate", "turn_in_place"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Kinematics.{name} must be a positive finite number, got {v}")
        if not (math.isfinite(self.pitch) and -math.pi / 2 <= self.pitch <= math.pi / 2):
            raise ValueError(f"Kinematics.pitch must be in [-pi/2, pi/2] radians, got {self.pitch}")

    @property
    def step_m(self) -> float:
        """Distance flown per frame, metres."""
        return self.speed / self.fps

    @property
    def yaw_step(self) -> float:
        """Largest yaw change per frame, radians."""
        return self.max_yaw_rate / self.fps

    @classmethod
    def outdoor(cls, **kw) -> Kinematics:
        return cls(**kw)

    @classmethod
    def indoor(cls, **kw) -> Kinematics:
        kw.setdefault("speed", 0.8)
        kw.setdefault("pitch", math.radians(5.0))
        kw.setdefault("max_yaw_rate", math.radians(120.0))
        return cls(**kw)


@dataclass
class Body:
    """The drone body: position (metres, world frame), heading ``yaw`` (radians, CCW from east)."""

    x: float
    y: float
    z: float
    yaw: float = 0.0

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])

    def camera(self, kin: Kinematics) -> np.ndarray:
        """``world_T_camera`` float64 (4, 4) of the camera mount (OpenCV axes, camera to world)."""
        return camera_pose(self.x, self.y, self.z + kin.camera_up, self.yaw, kin.pitch)

    def pose(self) -> tuple[float, float, float]:
        """``(x, y, yaw)`` on the map."""
        return (float(self.x), float(self.y), float(self.yaw))


@dataclass
class PathFollower:
    """Follows a polyline of waypoints one kinematic step at a time.

    ``set_path`` takes the planner's waypoints (float (K, 2|3) world metres, the drone's cell first);
    ``step`` moves the body by at most one frame's distance and returns the distance flown.
    """

    kin: Kinematics
    waypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    index: int = 0
    """Index of the waypoint the drone is heading to."""
    reach_m: float = 1e-6

    def set_path(self, waypoints: np.ndarray, body: Body) -> None:
        """A new plan. Skips the first waypoint when it is the centre of the cell the drone is in."""
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, np.asarray(waypoints).shape[-1] or 2)[:, :2]
        self.waypoints = wp
        self.index = 1 if len(wp) > 1 else 0
        if len(wp) == 1 and np.hypot(*(wp[0] - body.xy)) <= self.reach_m:
            self.index = 1

    def clear(self) -> None:
        self.waypoints = np.zeros((0, 2))
        self.index = 0

    @property
    def done(self) -> bool:
        """No waypoint left to fly to."""
        return self.index >= len(self.waypoints)

    def heading_to_target(self, body: Body) -> float | None:
        if self.done:
            return None
        d = self.waypoints[self.index] - body.xy
        if np.hypot(*d) < 1e-9:
            return None
        return math.atan2(d[1], d[0])

    def step(self, body: Body) -> float:
        """One frame: turn towards the target waypoint, fly along the path if roughly facing it.

        Returns the horizontal distance flown this frame (metres).
        """
        kin = self.kin
        budget = kin.step_m
        flown = 0.0
        turned = False
        while budget > 1e-12 and not self.done:
            target = self.waypoints[self.index]
            d = target - body.xy
            dist = float(np.hypot(*d))
            if dist <= self.reach_m:
                self.index += 1
                continue
            if not turned:
                err = wrap_angle(math.atan2(d[1], d[0]) - body.yaw)
                dyaw = max(-kin.yaw_step, min(kin.yaw_step, err))
                body.yaw = wrap_angle(body.yaw + dyaw)
                turned = True
                if abs(err - dyaw) > kin.turn_in_place:
                    break  # still facing too far away: turn first, fly on the next frame
            move = min(budget, dist)
            body.x += d[0] / dist * move
            body.y += d[1] / dist * move
            flown += move
            budget -= move
            if move >= dist - 1e-12:
                self.index += 1
        return flown

    def scan(self, body: Body, rate_share: float = 0.5) -> None:
        """Hover and turn at a share of the yaw rate (looking around while there is no path)."""
        body.yaw = wrap_angle(body.yaw + rate_share * self.kin.yaw_step)
