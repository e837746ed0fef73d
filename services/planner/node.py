"""The planner node: wires :class:`services.planner.core.PlannerCore` to a bus (Zenoh or the FakeBus).

Subscriptions, per drone (``vgf/<drone>/...`` with ``--runtime.drone-id``, else ``vgf/*/...``; every
drone has its own queues). Each message goes to the state of the drone its key names, through the
runtime's per-drone dispatcher (:class:`services.runtime.drones.Drones`: a core and a track per drone,
created on the drone's first message):

* ``plan/goal`` (Goal): a new goal, a fresh D* Lite search. The same goal again (a client re-sending
  until it sees a Path with its ``goal_id``) changes nothing and is answered with the current plan; a
  new goal sooner than ``goal_min_interval_s`` after the last is refused (``goals_rate_limited``).
  Goals are saved in ``state_dir`` and reloaded at start.
* ``pose`` (Pose, newest only): the drone's cell, ``move_start`` (km update) and a repair;
* ``map/prior`` (HeightMap, newest only): the whole map, taken only while the planner has no map from
  the mapper (the mapper answers a prior with the whole new map as a tile);
* ``map/update`` (HeightMapTile, FIFO: every tile counts): the changed window. A tile older than the
  map in ``(epoch, version)`` is dropped (``tiles_stale``); one that covers the whole grid replaces the
  map (a new prior's geometry); one whose grid shape, origin, resolution or bounds do not match the map
  is rejected (``tiles_rejected``) and the map kept; an empty (0 x 0) tile changes nothing.

A planner that starts after the mapper (or restarts) has no map for a drone: while a drone has a goal, a
pose or a tile but no map, the node asks ``vgf/<drone>/map/height`` (the mapper's whole current map) at
most every ``map_query_s`` seconds (``maps_queried``, ``maps_recovered``), and plans on the reply.

Output: ``vgf/<drone>/plan/path`` (Path). A new plan (``ok`` / ``no-path``, with ``reason``) whenever the
plan changes, and for every tile planned on a Path: the new plan, or ``"unchanged"`` (no waypoints)
when it still holds; either carries the tile's ``frame_seq`` / ``frame_stamp``. A goal is always
answered (``no-path``, ``"no map yet"`` while there is no map). Data it cannot use (tiles for a drone
with no goal) is said once per drone at WARNING and counted (``tiles_without_goal``).

Subscriptions run on their own threads; one lock serialises every core.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import numpy as np

from proto import Goal, HeightMap, HeightMapTile, Path, Pose, keys
from services.planner.config import PlannerConfig
from services.planner.core import PlannerCore, PlanResult, TileRejected
from services.runtime.bus import BaseBus, Outputs
from services.runtime.drones import Drones
from services.runtime.ownership import FleetShare, handoff_requester

GOALS_FILE = "goals.json"


@dataclass
class DroneTrack:
    """What the node keeps per drone beside its core."""

    goal: Goal | None = None
    goal_at: float = -math.inf
    """monotonic time the goal was taken."""
    map_epoch: int = -1
    """Mapper epoch of the map held (-1: none; 0: a client's prior)."""
    map_version: int = -1
    frame: tuple[int, float] | None = None
    """(seq, stamp) of the frame behind the newest tile taken."""
    warned_no_goal: bool = False
    last_query: float = -math.inf


@dataclass
class PlannerDrone:
    """One drone's state in the node: its D* Lite core and what the node tracks beside it."""

    core: PlannerCore
    track: DroneTrack = field(default_factory=DroneTrack)


class GoalStore:
    """Each drone's goal in ``<folder>/goals.json`` (written atomically on every new goal)."""

    def __init__(self, folder: str) -> None:
        self.path = FsPath(folder) / GOALS_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def load(self) -> dict[str, Goal]:
        try:
            raw = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        out = {}
        for drone, g in raw.items():
            out[drone] = Goal(
                drone_id=drone, goal_id=g["goal_id"], x=g["x"], y=g["y"], z=g["z"], stamp=g["stamp"]
            )
        return out

    def save(self, goals: dict[str, Goal]) -> None:
        data = {
            d: {"goal_id": g.goal_id, "x": g.x, "y": g.y, "z": g.z, "stamp": g.stamp}
            for d, g in goals.items()
        }
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as f:
            json.dump(data, f)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.path)


class PlannerNode:
    """One ``PlannerCore`` per drone, fed from the bus; publishes a Path whenever a plan changes and an
    answer for every tile."""

    def __init__(self, bus: BaseBus, cfg: PlannerConfig) -> None:
        self.bus = bus
        self.cfg = cfg
        only = cfg.runtime.drone_id
        self.drones: Drones[PlannerDrone] = Drones(self._new_drone, count=bus.count, log=bus.log, only=only)
        """Every drone's core and track, created on its first message (or saved goal)."""
        self.share: FleetShare | None = FleetShare(bus, cfg.fleet, bus.service) if cfg.fleet.shard else None
        """This instance's share of the fleet (``--fleet.shard``), else None: every drone is served here."""
        if self.share is not None:
            bus.set_drones_source(self.served)
        self._plan_seq = 0
        self._lock = threading.Lock()
        self._goal_store = GoalStore(cfg.state_dir) if cfg.state_dir else None
        if self._goal_store is not None:
            try:
                goals = self._goal_store.load()
            except (OSError, ValueError, KeyError, TypeError) as exc:
                bus.log.warning("could not read the saved goals in %s: %r", self._goal_store.path, exc)
                goals = {}
            if self.share is not None:  # a shared fleet: the goals of the drones this instance owns
                goals = {d: g for d, g in goals.items() if self.share.serves(d)}
            for drone, goal in goals.items():
                self.core(drone).set_goal(goal.x, goal.y)
                self.track(drone).goal = goal
            if goals:
                bus.count("goals_restored", len(goals))
                bus.log.info("restored the goals of %s from %s", sorted(goals), self._goal_store.path)

        def key(stream: str) -> str:
            return keys.drone_key(only, stream) if only else keys.any_drone(stream)

        route = self.drones.route
        owned = self.share is not None and cfg.fleet.subscribe == "owned"
        # --fleet.subscribe owned: every drone's goals (to learn its id), the owned drones' other streams
        bus.subscribe(key("goal"), Goal, route(self.on_goal), with_key=True, filtered=not owned)
        streams = [
            bus.subscribe(
                key("pose"), Pose, route(self.on_pose), latest_only=True, with_key=True, dynamic=owned
            ),
            bus.subscribe(
                key("prior"), HeightMap, route(self.on_prior), latest_only=True, with_key=True, dynamic=owned
            ),
            bus.subscribe(key("update"), HeightMapTile, route(self.on_tile), with_key=True, dynamic=owned),
        ]
        if owned:
            assert self.share is not None
            names = ("pose", "prior", "update")

            def gain(d: str) -> None:
                for sub, n in zip(streams, names):
                    bus.add_key(sub, keys.drone_key(d, n))

            def lose(d: str) -> None:
                for sub, n in zip(streams, names):
                    bus.remove_key(sub, keys.drone_key(d, n))

            self.share.watch_owned(gain, lose)
        bus.declare_queryable(key("goal"), self.on_goal_query)

    # ------------------------------------------------------------------ fleet
    def _new_drone(self, drone_id: str) -> PlannerDrone | None:
        """A new drone's state; in a shared fleet, with the goal of the instance that held it (handoff),
        and None (``not_owned``) for a drone another instance serves."""
        if self.share is not None:
            self.share.track(drone_id)
            if not self.share.serves(drone_id):  # --fleet.subscribe owned: a goal of another's drone
                self.bus.count("not_owned")
                return None
        st = PlannerDrone(PlannerCore(self.cfg.costmap))
        if self.share is not None:
            goal = self._take_over(drone_id)
            if goal is not None:
                st.core.set_goal(goal.x, goal.y)
                st.track.goal, st.track.goal_at = goal, time.monotonic()
        return st

    def _take_over(self, drone_id: str) -> Goal | None:
        """Ask the instance that held ``drone_id`` for its goal (``plan/goal?handoff=<me>``; it releases
        the drone as it answers). None when no live instance held one (the client re-sends its goal)."""
        assert self.share is not None
        sel = f"{keys.goal_key(drone_id)}?{self.share.handoff_params()}"
        try:
            replies = self.bus.query(sel, Goal, timeout=self.cfg.fleet.handoff_timeout_s)
        except Exception as exc:  # no answer: the client's re-sent goal will do
            self.bus.log.info("handoff query for %s failed: %r", drone_id, exc)
            replies = []
        goals = [g for g in replies if isinstance(g, Goal) and g.drone_id == drone_id]
        if not goals:
            self.bus.count("takeovers_without_state")
            return None
        goal = max(goals, key=lambda g: g.stamp)
        self.bus.count("handoffs_in")
        self.bus.log.info("took %s over with its goal %d", drone_id, goal.goal_id)
        return goal

    def served(self) -> dict[str, int]:
        """The drones this instance serves now, each with its map version (Status ``drones``)."""
        share = self.share
        return {
            d: max(st.track.map_version, 0)
            for d, st in self.drones.items()
            if share is None or share.serves(d)
        }

    def on_goal_query(self, key: str, params: dict[str, str]):
        """``plan/goal``: the goal this instance holds for the drone. With ``handoff=<instance>`` (a new
        owner taking the drone over) the drone is released: dropped here, its messages refused."""
        if key.split("/")[1] in keys.RESERVED_DRONE_IDS:
            return None
        drone = self.drones.drone_of(key)
        if drone is None:
            raise ValueError(f"{key!r}: not a valid drone key")
        to = handoff_requester(params, self.bus.instance)
        if to is None and self.share is not None and not self.share.serves(drone):
            raise LookupError(f"drone {drone!r} is served by another instance")
        with self._lock:
            st = self.drones.states.get(drone)
            goal = st.track.goal if st is not None else None
            if to is not None and st is not None:
                self.drones.pop(drone)
                if self.share is not None:
                    self.share.release(drone, to)
        if goal is None:
            raise LookupError(f"no goal for drone {drone!r}")
        return goal

    def _drone(self, drone_id: str) -> PlannerDrone:
        st = self.drones.get(drone_id)
        assert st is not None  # no limit on the planner's drones: a state is always created
        return st

    def core(self, drone_id: str) -> PlannerCore:
        return self._drone(drone_id).core

    def track(self, drone_id: str) -> DroneTrack:
        return self._drone(drone_id).track

    @property
    def cores(self) -> dict[str, PlannerCore]:
        """Each drone's core (a snapshot)."""
        return {d: st.core for d, st in self.drones.items()}

    @property
    def tracks(self) -> dict[str, DroneTrack]:
        """Each drone's track (a snapshot)."""
        return {d: st.track for d, st in self.drones.items()}

    # ------------------------------------------------------------------ handlers
    def on_goal(self, d: str, st: PlannerDrone, msg: Goal) -> Outputs:
        if self.share is not None and not self.share.serves(d):  # held, but another instance's now
            self.bus.count("not_owned")
            return None
        with self._lock:
            tr, core = st.track, st.core
            g = tr.goal
            if g is not None and (g.goal_id, g.x, g.y, g.z) == (msg.goal_id, msg.x, msg.y, msg.z):
                self.bus.count("goals_repeated")  # a re-send: confirm with the current plan
                return self._answer(d, core.last_plan)
            now = time.monotonic()
            if self.cfg.goal_min_interval_s > 0 and now - tr.goal_at < self.cfg.goal_min_interval_s:
                self.bus.count("goals_rate_limited")
                self.bus._ratelog.warning(
                    f"goal-rate:{d}",
                    "goal %d for %s refused: less than %.2f s after the last one",
                    msg.goal_id,
                    d,
                    self.cfg.goal_min_interval_s,
                )
                return None
            core.set_goal(msg.x, msg.y)
            tr.goal, tr.goal_at, tr.warned_no_goal = msg, now, False
            self.bus.count("goals")
            self._save_goals()
            self._recover_map(d)
            if not core.has_map:
                return self._publish(d, self._waiting(d, "no map yet"))
            return self._replan(d, force=True)

    def on_pose(self, d: str, st: PlannerDrone, msg: Pose) -> Outputs:
        with self._lock:
            core = st.core
            before = core.last_plan
            core.set_pose(msg.x, msg.y)
            if self._recover_map(d):
                return self._replan(d)
            if not self.cfg.replan_on_pose and before is not None:
                return None
            return self._replan(d)

    def on_prior(self, d: str, st: PlannerDrone, msg: HeightMap) -> Outputs:
        with self._lock:
            tr = st.track
            if not np.isfinite(msg.heights).any():
                self.bus.count("priors_rejected")
                self.bus.log.warning("prior for %s refused: no cell has a finite height", d)
                return None
            if tr.map_epoch > 0:  # a map from the mapper: its tile of the new prior follows
                self.bus.count("priors_ignored")
                return None
            st.core.set_map(msg)
            tr.map_epoch, tr.map_version = 0, msg.version
            self.bus.count("maps")
            return self._replan(d)

    def on_tile(self, d: str, st: PlannerDrone, msg: HeightMapTile) -> Outputs:
        with self._lock:
            core, tr = st.core, st.track
            if (msg.epoch, msg.version) < (tr.map_epoch, tr.map_version) and msg.epoch < tr.map_epoch:
                self.bus.count("tiles_stale")
                self.bus._ratelog.warning(
                    f"stale:{d}",
                    "tile of %s from mapper epoch %s dropped: the map is from epoch %s",
                    d,
                    msg.epoch,
                    tr.map_epoch,
                )
                return None
            h, w = msg.heights.shape
            whole = (msg.row0, msg.col0, h, w) == (0, 0, msg.grid_rows, msg.grid_cols)
            if whole:
                core.set_map(msg)
                self.bus.count("maps")
                changed = -1
            elif h == 0 or w == 0:
                if not core.has_map:
                    self._recover_map(d)
                changed = 0
            else:
                try:
                    changed = core.apply_tile(msg)
                except TileRejected as exc:
                    self.bus.count("tiles_rejected")
                    self.bus._ratelog.warning(f"tile:{d}", "rejected tile on %s: %s", keys.update_key(d), exc)
                    if not core.has_map:
                        self._recover_map(d)
                    return None
                self.bus.count("tiles_applied")
                self.bus.count("cells_changed", changed)
                self.bus.set_metric(f"{d}.update_ms", core.last_update_ms)
            if core.has_map:
                tr.map_epoch, tr.map_version = msg.epoch, msg.version
            if msg.frame_seq is not None and msg.frame_stamp is not None:
                tr.frame = (msg.frame_seq, msg.frame_stamp)
            if tr.goal is None:
                self.bus.count("tiles_without_goal")
                if not tr.warned_no_goal:
                    tr.warned_no_goal = True
                    self.bus.log.warning(
                        "map tiles for %s arrive but it has no goal: send one on %s", d, keys.goal_key(d)
                    )
                return None
            out = self._replan(d)
            if out is None and core.last_plan is not None and msg.frame_seq is not None:
                return self._publish(d, core.last_plan, unchanged=True)
            return out

    def _recover_map(self, drone_id: str) -> bool:
        """Ask the mapper for the drone's current map when the core has none (rate-limited); True when
        a map arrived."""
        core = self.core(drone_id)
        tr = self.track(drone_id)
        period = self.cfg.map_query_s
        if core.has_map or period <= 0:
            return False
        now = time.monotonic()
        if now - tr.last_query < period:
            return False
        tr.last_query = now
        self.bus.count("maps_queried")
        try:
            replies = self.bus.query(
                keys.height_key(drone_id), HeightMap, timeout=self.cfg.map_query_timeout_s
            )
        except Exception as exc:  # no mapper, a bad reply: plan on the next prior instead
            self.bus.log.info("map query for %s failed: %r", drone_id, exc)
            return False
        for reply in replies:
            if isinstance(reply, HeightMap) and reply.drone_id == drone_id:
                core.set_map(reply)
                tr.map_epoch, tr.map_version = reply.epoch or 0, reply.version
                self.bus.count("maps_recovered")
                self.bus.log.info(
                    "map of %s (epoch %s, version %d) from map/height", drone_id, reply.epoch, reply.version
                )
                return True
        return False

    def _save_goals(self) -> None:
        if self._goal_store is None:
            return
        goals = {d: st.track.goal for d, st in self.drones.items() if st.track.goal is not None}
        try:
            self._goal_store.save(goals)  # type: ignore[arg-type]
        except OSError as exc:
            self.bus.count("goal_save_errors")
            self.bus.log.error("saving the goals to %s failed: %r", self._goal_store.path, exc)

    # ------------------------------------------------------------------ planning
    def _waiting(self, drone_id: str, reason: str) -> PlanResult:
        return self.core(drone_id).no_path(reason)

    def _replan(self, drone_id: str, force: bool = False) -> Outputs:
        core = self.core(drone_id)
        result = core.plan()
        if result is None:
            return None
        self.bus.set_metric(f"{drone_id}.replan_ms", result.replan_ms)
        self.bus.set_metric(f"{drone_id}.expansions", float(result.expansions))
        if not result.changed and not force:
            return None
        if result.changed:
            if result.status != "ok":
                self.bus.count("no_path")
                self.bus.log.info("no path for %s: %s", drone_id, result.reason)
            else:
                if result.escaped:
                    self.bus.count("escapes")
                if result.near_goal:
                    self.bus.count("near_goal")
                if result.reason:
                    self.bus.log.info("plan for %s: %s", drone_id, result.reason)
        return self._publish(drone_id, result)

    def _answer(self, drone_id: str, result: PlanResult | None) -> Outputs:
        """Publish ``result`` again (a confirmation), or say why there is no plan yet."""
        core = self.core(drone_id)
        if result is None:
            return self._publish(
                drone_id, self._waiting(drone_id, "no map yet" if not core.has_map else "no pose yet")
            )
        return self._publish(drone_id, result)

    def _publish(self, drone_id: str, result: PlanResult, unchanged: bool = False) -> Outputs:
        tr = self.track(drone_id)
        self._plan_seq += 1
        frame = tr.frame
        path = Path(
            drone_id=drone_id,
            goal_id=tr.goal.goal_id if tr.goal is not None else 0,
            plan_seq=self._plan_seq,
            status="unchanged" if unchanged else result.status,
            waypoints=np.zeros((0, 3)) if unchanged else result.waypoints,
            cost=result.cost,
            replan_ms=result.replan_ms,
            map_version=max(tr.map_version, 0),
            map_epoch=max(tr.map_epoch, 0),
            frame_seq=frame[0] if frame is not None else None,
            frame_stamp=frame[1] if frame is not None else None,
            reason=result.reason[:256],
        )
        self.bus.count("unchanged_published" if unchanged else "plans_published")
        return [(keys.path_key(drone_id), path)]
