"""The simulated drone: kinematics that follow a planned path, and a live Zenoh client.

Two parts:

* :class:`Body`, :class:`Kinematics` and :class:`PathFollower` are pure logic (no transport). A
  multirotor moves at a set speed in the horizontal plane at a fixed flight altitude, one frame per
  step (``speed / fps`` metres); it turns towards the next waypoint at a bounded yaw rate and turns on
  the spot while the heading error is large, so that the camera (mounted on the body, looking along
  the heading, pitched down) sees where the drone is going. The navigation episodes
  (:mod:`sim.episodes`) and the live client use the same code.
* :class:`LiveDrone` (``python -m sim.drone``): renders JPEG camera frames from a city at a set rate
  and publishes them with the pose over Zenoh (``proto`` messages and keys), sends a Goal, follows the
  Path the planner publishes. See ``proto/README.md`` for the wire format.

Path following: the planner's waypoints are cell centres of an 8-connected path without corner
cutting, the drone's cell first. The drone flies straight from where it is to the next waypoint's
centre; a straight segment from any point of a cell to the centre of a neighbour stays inside the
2 x 2 block of cells that the planner checked, so following never leaves the planned cells.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from services.runtime.delivery import Unconfirmed
from sim.render import camera_pose


def prior_id_of(prior: np.ndarray) -> int:
    """A stable ``prior_id`` for a prior raster: the same content always gets the same id (a restarted
    drone sending the same prior keeps the mapper's refined map), other content another one."""
    import hashlib

    h = hashlib.blake2b(np.ascontiguousarray(prior, dtype=np.float32).tobytes(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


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


# =====================================================================================================
# The live client over Zenoh
# =====================================================================================================


@dataclass
class LiveDroneConfig:
    """``python -m sim.drone``: a simulated drone flying one episode against the running services."""

    drone: str = "d1"
    """Drone id (the ``<drone>`` of every key)."""
    connect: str = "tcp/127.0.0.1:7447"
    """Zenoh router to join (client mode)."""
    zenoh_config: str = ""
    """Zenoh json5 file for the session (credentials, TLS); empty = the safe default."""
    style: str = "sprawl_blocks"
    """City style (sim.city.STYLES)."""
    city_seed: int = 9000
    size_m: float = 0.0
    """Side of the outdoor city, metres; 0 = the default (1024 m)."""
    episode_seed: int = 0
    altitude: float = 20.0
    """Flight altitude, metres (10-30 outdoors; the planner must run with the same)."""
    disturb: float = 0.3
    """Share of wrong cells in the prior the drone sends."""
    rate_hz: float = 10.0
    """Frames (and poses) published per second; the drone moves one kinematic step per frame."""
    jpeg_quality: int = 90
    send_depth: bool = False
    """Attach the rendered depth to each frame (RGB-D models)."""
    max_frames: int = 0
    """Stop after this many frames; 0 = the episode's step budget."""
    wait_s: float = 30.0
    """How long to wait for the services (subscribers) and for the first path."""
    resend_s: float = 1.0
    """Re-send the prior until the mapper confirms it (a MapInfo naming its prior_id) and the goal until
    the planner does (a Path naming its goal_id), this often; both again whenever a planner or mapper
    instance (re)appears, and the prior whenever the mapper says it has no map for the drone."""


class LiveDrone:
    """Publishes Frames (JPEG) and Poses rendered from a city, sends a prior and a Goal, follows Paths.

    The loop is lock-stepped by frames: every published frame advances the drone by one kinematic step
    (``speed / fps`` metres), so a slow machine flies slower in wall time but sees the same sequence.
    Malformed Path messages are counted (``bad_messages``) and ignored.
    """

    def __init__(self, cfg: LiveDroneConfig, city=None, episode=None, kin: Kinematics | None = None) -> None:
        from sim import city as simcity
        from sim import episodes as E

        self.cfg = cfg
        self.city = city or simcity.generate(cfg.style, cfg.city_seed, size_m=cfg.size_m or None)
        self.episode = episode or E.make_episode(self.city, cfg.episode_seed, cfg.altitude, cfg.disturb)
        ep = self.episode
        self.kin = kin or (Kinematics.indoor() if ep.indoor else Kinematics.outdoor())
        self.body = Body(
            ep.start[0],
            ep.start[1],
            ep.altitude,
            yaw=math.atan2(ep.goal[1] - ep.start[1], ep.goal[0] - ep.start[0]),
        )
        self.follower = PathFollower(self.kin)
        self.counters = {
            "frames": 0,
            "paths": 0,
            "paths_no_path": 0,
            "paths_unchanged": 0,
            "tiles": 0,
            "map_infos": 0,
            "bad_messages": 0,
            "goals_sent": 0,
            "priors_sent": 0,
            "overruns": 0,
        }
        self.session_id = int(time.time() * 1000)
        """This flight's drone session id (Frame.session): a restarted drone is a new epoch at once."""
        self.prior_id = prior_id_of(self.episode.prior)
        self.goal_id = 1
        self.pending = Unconfirmed(cfg.resend_s)
        """The prior and the goal until the mapper and the planner confirm them."""
        self.confirmed: dict[str, float] = {}
        """name -> time.monotonic() of the first confirmation (prior, goal)."""
        self.paths: list[np.ndarray] = []
        self.trajectory: list[tuple[float, float, float]] = [self.body.pose()]
        self.frame_log: list[tuple[int, float, tuple[float, float, float]]] = []
        """(seq, stamp, pose) of every published frame."""
        self.path_log: list[tuple[float, int, int, str, int | None, float | None]] = []
        """(arrival time, plan_seq, map_version, status, frame_seq, frame_stamp) of every Path."""
        self.tile_log: list[tuple[float, int, float, tuple[int, int, int, int], int | None]] = []
        """(arrival time, version, stamp, (row0, col0, h, w), frame_seq) of every map tile."""
        import threading

        self._lock = threading.Lock()
        self._latest_path = None
        self._path_seen = 0
        self._reappeared = threading.Event()
        self._prior_wanted = threading.Event()
        """Set from a Zenoh callback (no blocking put there): the flight loop sends the prior again."""
        self.session = None

    # ------------------------------------------------------------------ zenoh
    def open(self) -> None:
        import zenoh

        from proto import HeightMapTile, MapInfo, Path, keys
        from services.runtime.config import RuntimeConfig, open_session
        from services.runtime.delivery import declare_publisher

        d = self.cfg.drone
        rc = RuntimeConfig(
            service="drone",
            instance=f"drone-{d}",
            mode="client",
            connect=[self.cfg.connect],
            zenoh_config=self.cfg.zenoh_config or None,
        )
        self.session = open_session(rc)
        s = self.session
        self.pub_frame = declare_publisher(s, keys.frame_key(d))  # droppable: the newest frame counts
        self.pub_pose = declare_publisher(s, keys.pose_key(d))
        self.pub_prior = declare_publisher(s, keys.prior_key(d))  # state: reliable, BLOCK
        self.pub_goal = declare_publisher(s, keys.goal_key(d))

        def on_path(sample: zenoh.Sample) -> None:
            msg = self._decoded(sample, Path)
            if msg is None:
                return
            now = time.time()
            if msg.goal_id == self.goal_id and self.pending.confirm("goal"):
                self.confirmed.setdefault("goal", time.monotonic())
            with self._lock:
                self.counters["paths"] += 1
                self.path_log.append(
                    (now, msg.plan_seq, msg.map_version, msg.status, msg.frame_seq, msg.frame_stamp)
                )
                if msg.status == "unchanged":  # the plan being flown still holds
                    self.counters["paths_unchanged"] += 1
                    return
                if msg.status != "ok":
                    self.counters["paths_no_path"] += 1
                self._latest_path = msg

        def on_tile(sample: zenoh.Sample) -> None:
            msg = self._decoded(sample, HeightMapTile)
            if msg is None:
                return
            with self._lock:
                self.counters["tiles"] += 1
                h, w = msg.heights.shape
                self.tile_log.append(
                    (time.time(), msg.version, msg.stamp, (msg.row0, msg.col0, h, w), msg.frame_seq)
                )

        def on_info(sample: zenoh.Sample) -> None:
            msg = self._decoded(sample, MapInfo)
            if msg is None:
                return
            self.counters["map_infos"] += 1
            if msg.state == "mapping" and msg.prior_id == self.prior_id:
                if self.pending.confirm("prior"):
                    self.confirmed.setdefault("prior", time.monotonic())
            elif "prior" not in self.pending.pending():
                self._prior_wanted.set()  # the mapper holds another map, or none: the loop sends ours

        def on_alive(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._reappeared.set()

        self._subs = [
            s.declare_subscriber(keys.path_key(d), on_path),
            s.declare_subscriber(keys.update_key(d), on_tile),
            s.declare_subscriber(keys.info_key(d), on_info),
            s.liveliness().declare_subscriber("vgf/alive/planner/**", on_alive, history=False),
            s.liveliness().declare_subscriber("vgf/alive/mapper/**", on_alive, history=False),
        ]

    def _decoded(self, sample, msg_type):
        """The sample as ``msg_type`` for this drone, or None (counted as ``bad_messages``)."""
        from proto import ProtoError, decode

        try:
            msg = decode(sample.payload.to_bytes(), msg_type)
        except ProtoError:
            self.counters["bad_messages"] += 1
            return None
        if msg.drone_id != self.cfg.drone:
            self.counters["bad_messages"] += 1
            return None
        return msg

    def close(self) -> None:
        if self.session is not None:
            for sub in getattr(self, "_subs", []):
                try:
                    sub.undeclare()
                except Exception:  # noqa: BLE001 - closing anyway
                    pass
            self.session.close()
            self.session = None

    def __enter__(self) -> LiveDrone:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @staticmethod
    def _wait_matching(pub, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not getattr(pub.matching_status, "matching", False):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return True

    def prior_message(self):
        from proto import HeightMap

        ep = self.episode
        return HeightMap(
            drone_id=self.cfg.drone,
            version=0,
            x0=ep.origin[0],
            y0=ep.origin[1],
            res=ep.res,
            heights=ep.prior.astype(np.float32),
            confidence=np.ones_like(ep.prior, np.float32),
            prior_id=self.prior_id,
        )

    def send_prior(self) -> None:
        """Put the prior, and keep re-sending it until the mapper confirms it."""
        from proto import encode

        data = encode(self.prior_message())

        def put() -> None:
            self.pub_prior.put(data)
            self.counters["priors_sent"] += 1

        self.pending.send("prior", put)

    def send_goal(self) -> None:
        """Put the goal, and keep re-sending it until a Path names it."""
        from proto import Goal, encode

        ep = self.episode
        data = encode(
            Goal(drone_id=self.cfg.drone, goal_id=self.goal_id, x=ep.goal[0], y=ep.goal[1], z=ep.altitude)
        )

        def put() -> None:
            self.pub_goal.put(data)
            self.counters["goals_sent"] += 1

        self.pending.send("goal", put)

    def send_prior_and_goal(self) -> None:
        self.send_prior()
        self.publish_pose(0)
        self.send_goal()

    def publish_pose(self, seq: int) -> None:
        from proto import Pose, encode

        b = self.body
        msg = Pose(drone_id=self.cfg.drone, seq=seq, x=b.x, y=b.y, z=b.z, yaw=b.yaw, session=self.session_id)
        self.pub_pose.put(encode(msg))

    def publish_frame(self, seq: int) -> float:
        """Render and publish one frame at the body's camera pose; returns its stamp."""
        from proto import Frame, Intrinsics, encode, encode_image
        from sim import render

        n = 224
        intr = render.camera_intrinsics(n, n)
        T = self.body.camera(self.kin)
        rgb, depth = render.render(self.city, T, intr, n, n)
        stamp = time.time()
        msg = Frame(
            drone_id=self.cfg.drone,
            seq=seq,
            stamp=stamp,
            image=encode_image(rgb, "jpeg", jpeg_quality=self.cfg.jpeg_quality),
            intrinsics=Intrinsics(fx=float(intr[0]), fy=float(intr[1]), cx=float(intr[2]), cy=float(intr[3])),
            world_T_camera=T.astype(np.float64),
            depth=depth.astype(np.float32) if self.cfg.send_depth else None,
            drone_pose=np.array([self.body.x, self.body.y, self.body.z, self.body.yaw], np.float64),
            session=self.session_id,
        )
        self.pub_frame.put(encode(msg))
        self.counters["frames"] += 1
        self.frame_log.append((seq, stamp, self.body.pose()))
        return stamp

    # ------------------------------------------------------------------ flight
    def wait_services(self) -> bool:
        """Wait until frames, priors and goals have subscribers (SLAM, mapper, planner)."""
        t = self.cfg.wait_s
        return all(self._wait_matching(p, t) for p in (self.pub_frame, self.pub_prior, self.pub_goal))

    def fly(self, stop=None) -> dict:
        """Fly the episode; returns ``{"outcome", "reason", "frames", "flown_m", ...}``."""
        ep = self.episode
        res, (x0, y0) = ep.res, ep.origin
        blocked = ep.blocked_true()
        H, W = blocked.shape
        goal_cell = ep.cell(*ep.goal)
        if not self.wait_services():
            return self._result("no_services", "no subscriber for frames / priors / goals", 0.0)
        self.send_prior_and_goal()
        budget = self.cfg.max_frames or int(2.5 * ep.shortest_m / self.kin.step_m) + 200
        period = 1.0 / self.cfg.rate_hz
        flown = 0.0
        outcome, reason = "timeout", f"{budget} frames"
        have_path = False
        t_first = time.monotonic()
        next_t = time.monotonic()
        seq = 0
        while seq < budget:
            if stop is not None and stop.is_set():
                outcome, reason = "stopped", "asked to stop"
                break
            if self._reappeared.is_set():
                # a service instance (re)appeared: send the prior and the goal again, until confirmed
                # (its token comes before its subscriptions: the re-sends cover the gap)
                self._reappeared.clear()
                self.send_prior_and_goal()
            if self._prior_wanted.is_set():
                self._prior_wanted.clear()
                self.send_prior()
            self.pending.tick()
            with self._lock:
                msg = self._latest_path
                self._latest_path = None
            if msg is not None:
                if msg.status == "ok" and len(msg.waypoints):
                    wp = np.asarray(msg.waypoints, dtype=np.float64)
                    self.follower.set_path(wp, self.body)
                    self.paths.append(wp.copy())
                    have_path = True
                else:
                    self.follower.clear()
                    have_path = False
            if not have_path and seq == 0 and time.monotonic() - t_first < self.cfg.wait_s:
                time.sleep(0.05)  # hover at the start until the first path arrives
                continue
            seq += 1
            self.publish_frame(seq)
            self.publish_pose(seq)
            px, py = self.body.x, self.body.y
            if have_path and not self.follower.done:
                flown += self.follower.step(self.body)
            elif not have_path:
                self.follower.scan(self.body)
            self.trajectory.append(self.body.pose())
            hit = None
            seg = math.hypot(self.body.x - px, self.body.y - py)
            n_chk = max(int(math.ceil(seg / (res / 4))), 1)
            for i in range(1, n_chk + 1):
                f = i / n_chk
                r = int(math.floor((py + f * (self.body.y - py) - y0) / res))
                c = int(math.floor((px + f * (self.body.x - px) - x0) / res))
                if not (0 <= r < H and 0 <= c < W) or blocked[r, c]:
                    hit = (r, c)
                    break
            if hit is not None:
                outcome, reason = "collision", f"entered cell {hit}"
                break
            if ep.cell(self.body.x, self.body.y) == goal_cell:
                outcome, reason = "success", ""
                break
            if have_path and self.follower.done:
                have_path = False
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.counters["overruns"] += 1
                next_t = time.monotonic()
        if outcome == "timeout" and seq == 0:
            outcome, reason = "no_path", "no path arrived"
        return self._result(outcome, reason, flown)

    def _result(self, outcome: str, reason: str, flown: float) -> dict:
        return {
            "outcome": outcome,
            "reason": reason,
            "frames": self.counters["frames"],
            "flown_m": flown,
            "shortest_m": self.episode.shortest_m,
            "counters": dict(self.counters),
            "unconfirmed": self.pending.pending(),
            "resends": self.pending.resends,
        }


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.drone``: fly one episode against running services; prints a JSON result."""
    import json
    import logging

    from services.runtime.configcli import parse_config

    cfg = parse_config(
        LiveDroneConfig,
        argv,
        prog="python -m sim.drone",
        description="Simulated drone: JPEG frames and poses over Zenoh, follows the planned path",
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    with LiveDrone(cfg) as drone:
        print(
            f"drone {cfg.drone}: {cfg.style} seed {cfg.city_seed}, start {drone.episode.start}, "
            f"goal {drone.episode.goal}, shortest {drone.episode.shortest_m:.0f} m",
            flush=True,
        )
        result = drone.fly()
    print(json.dumps(result), flush=True)
    return 0 if result["outcome"] == "success" else 1


if __name__ == "__main__":
    raise SystemExit(main())
