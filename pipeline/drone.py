"""The live simulated drone (``python -m pipeline.drone``): a Zenoh client of the running services.

It renders JPEG camera frames from a city at a set rate and publishes them with the pose over Zenoh
(``proto`` messages and keys), sends a prior and a Goal (re-sent until confirmed) and follows the Path
the planner publishes, with the kinematics of :mod:`sim.kinematics`. See ``proto/README.md`` for the
wire format.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from common.configcli import parse_config
from pipeline.episodes import make_episode
from proto import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Intrinsics,
    MapInfo,
    Path,
    Pose,
    ProtoError,
    decode,
    encode,
    encode_image,
    keys,
)
from services.runtime.config import DEFAULT_ROUTER, RuntimeConfig, open_session
from services.runtime.delivery import Unconfirmed, declare_publisher
from sim import city as simcity
from sim import render
from sim.kinematics import Body, Kinematics, PathFollower


def prior_id_of(prior: np.ndarray) -> int:
    """A stable ``prior_id`` for a prior raster: the same content always gets the same id (a restarted
    drone sending the same prior keeps the mapper's refined map), other content another one."""
    h = hashlib.blake2b(np.ascontiguousarray(prior, dtype=np.float32).tobytes(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


# =====================================================================================================
# The live client over Zenoh
# =====================================================================================================


def drone_runtime(
    drone: str = "d1", connect: str = DEFAULT_ROUTER, zenoh_config: str | None = None
) -> RuntimeConfig:
    """How a simulated drone joins Zenoh: drone id ``drone``, client mode, the router at ``connect``,
    ``zenoh_config`` the json5 file of the session (credentials, TLS; None = the safe default)."""
    return RuntimeConfig(
        service="drone",
        drone_id=drone,
        mode="client",
        connect=[connect] if connect else [],
        zenoh_config=zenoh_config,
    )


@dataclass
class LiveDroneConfig:
    """``python -m pipeline.drone``: a simulated drone flying one episode against the running services."""

    runtime: RuntimeConfig = field(default_factory=drone_runtime)
    """How to join Zenoh: ``--runtime.drone-id`` is the ``<drone>`` of every key (default d1),
    ``--runtime.connect`` the router (client mode), ``--runtime.zenoh-config`` a json5 file for the
    session (credentials, TLS)."""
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
    instance appears or goes (a restart; a shared fleet moving the drone to another instance), and
    the prior whenever the mapper says it has no map for the drone."""

    def __post_init__(self) -> None:
        if not isinstance(self.runtime, RuntimeConfig):
            raise ValueError(f"runtime: expected a RuntimeConfig, got {type(self.runtime).__name__}")
        if self.runtime.drone_id is None:  # RuntimeConfig validates a given id (proto.keys)
            raise ValueError("runtime.drone_id: the simulated drone needs a drone id")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")

    @property
    def drone(self) -> str:
        """The drone id (``runtime.drone_id``), the ``<drone>`` of every key."""
        assert self.runtime.drone_id is not None
        return self.runtime.drone_id


class LiveDrone:
    """Publishes Frames (JPEG) and Poses rendered from a city, sends a prior and a Goal, follows Paths.

    The loop is lock-stepped by frames: every published frame advances the drone by one kinematic step
    (``speed / fps`` metres), so a slow machine flies slower in wall time but sees the same sequence.
    Malformed Path messages are counted (``bad_messages``) and ignored.
    """

    def __init__(self, cfg: LiveDroneConfig, city=None, episode=None, kin: Kinematics | None = None) -> None:
        self.cfg = cfg
        self.city = city or simcity.generate(cfg.style, cfg.city_seed, size_m=cfg.size_m or None)
        self.episode = episode or make_episode(self.city, cfg.episode_seed, cfg.altitude, cfg.disturb)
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
        self._lock = threading.Lock()
        self._latest_path = None
        self._path_seen = 0
        self._reappeared = threading.Event()
        self._prior_wanted = threading.Event()
        """Set from a Zenoh callback (no blocking put there): the flight loop sends the prior again."""
        self.session = None

    # ------------------------------------------------------------------ zenoh
    def open(self) -> None:
        d = self.cfg.drone
        self.session = open_session(self.cfg.runtime)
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
            # an instance appeared (a restart) or went (in a shared fleet another instance takes this
            # drone over): either way the prior and the goal go out again until confirmed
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

    def prior_message(self) -> HeightMap:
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
        data = encode(self.prior_message())

        def put() -> None:
            self.pub_prior.put(data)
            self.counters["priors_sent"] += 1

        self.pending.send("prior", put)

    def send_goal(self) -> None:
        """Put the goal, and keep re-sending it until a Path names it."""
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
        b = self.body
        msg = Pose(drone_id=self.cfg.drone, seq=seq, x=b.x, y=b.y, z=b.z, yaw=b.yaw, session=self.session_id)
        self.pub_pose.put(encode(msg))

    def publish_frame(self, seq: int) -> float:
        """Render and publish one frame at the body's camera pose; returns its stamp."""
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
                # a service instance appeared or went: send the prior and the goal again, until confirmed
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
    """``python -m pipeline.drone``: fly one episode against running services; prints a JSON result."""
    cfg = parse_config(
        LiveDroneConfig,
        argv,
        prog="python -m pipeline.drone",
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
