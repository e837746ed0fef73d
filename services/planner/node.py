"""The planner node: wires :class:`services.planner.core.PlannerCore` to a bus (Zenoh or the FakeBus).

Subscriptions, per drone (``vgf/<drone>/...`` with ``--runtime.drone-id``, else ``vgf/*/...``):

* ``plan/goal`` (Goal): a new goal, a fresh D* Lite search;
* ``pose`` (Pose, newest only): the drone's cell, ``move_start`` (km update) and a repair;
* ``map/prior`` (HeightMap, newest only): the whole map (same geometry: an incremental update);
* ``map/update`` (HeightMapTile, FIFO: every tile counts): the changed window; a tile whose grid shape,
  origin, resolution or bounds do not match the map is rejected (``tiles_rejected``) and the map kept.

A planner that starts after the mapper (or restarts) has no map for a drone until the next prior: while
a drone has a goal or a pose but no map, the node asks ``vgf/<drone>/map/height`` (the mapper's whole
current map, refined cells included) at most every ``map_query_s`` seconds (``maps_queried``,
``maps_recovered``), and plans on the reply.

Output: ``vgf/<drone>/plan/path`` (Path: waypoints at cell centres and the flight altitude, cost in
metres, status ``ok`` / ``no-path``, ``replan_ms``, ``map_version``) whenever the plan changes. The
runtime's status queryable ``vgf/status/planner/<instance>`` shows the counters (``plans_published``,
``tiles_applied``, ``tiles_rejected``, ``no_path``, ``escapes``, ``near_goal``, ...) and the last
replan time per drone.

Subscriptions run on their own threads; one lock serialises every core.
"""

from __future__ import annotations

import threading
import time

from proto import Goal, HeightMap, HeightMapTile, Path, Pose, keys
from services.planner.config import PlannerConfig
from services.planner.core import PlannerCore, TileRejected
from services.runtime.bus import BaseBus, Outputs


class PlannerNode:
    """One ``PlannerCore`` per drone, fed from the bus; publishes a Path whenever a plan changes."""

    def __init__(self, bus: BaseBus, cfg: PlannerConfig) -> None:
        self.bus = bus
        self.cfg = cfg
        self.cores: dict[str, PlannerCore] = {}
        self._goal_ids: dict[str, int] = {}
        self._plan_seq = 0
        self._lock = threading.Lock()
        self._last_query: dict[str, float] = {}
        drone = cfg.runtime.drone_id

        def key(stream: str) -> str:
            return keys.drone_key(drone, stream) if drone else keys.any_drone(stream)

        bus.subscribe(key("goal"), Goal, self.on_goal)
        bus.subscribe(key("pose"), Pose, self.on_pose, latest_only=True)
        bus.subscribe(key("prior"), HeightMap, self.on_prior, latest_only=True)
        bus.subscribe(key("update"), HeightMapTile, self.on_tile)

    def core(self, drone_id: str) -> PlannerCore:
        if drone_id not in self.cores:
            self.cores[drone_id] = PlannerCore(self.cfg.costmap)
        return self.cores[drone_id]

    # ------------------------------------------------------------------ handlers
    def on_goal(self, msg: Goal) -> Outputs:
        with self._lock:
            self.core(msg.drone_id).set_goal(msg.x, msg.y)
            self._goal_ids[msg.drone_id] = msg.goal_id
            self.bus.count("goals")
            self._recover_map(msg.drone_id)
            return self._replan(msg.drone_id)

    def on_pose(self, msg: Pose) -> Outputs:
        with self._lock:
            core = self.core(msg.drone_id)
            before = core.last_plan
            core.set_pose(msg.x, msg.y)
            if self._recover_map(msg.drone_id):
                return self._replan(msg.drone_id)
            if not self.cfg.replan_on_pose and before is not None:
                return None
            return self._replan(msg.drone_id)

    def on_prior(self, msg: HeightMap) -> Outputs:
        with self._lock:
            self.core(msg.drone_id).set_map(msg)
            self.bus.count("maps")
            return self._replan(msg.drone_id)

    def on_tile(self, msg: HeightMapTile) -> Outputs:
        with self._lock:
            core = self.core(msg.drone_id)
            try:
                changed = core.apply_tile(msg)
            except TileRejected as exc:
                self.bus.count("tiles_rejected")
                self.bus.log.warning("rejected tile on %s: %s", keys.update_key(msg.drone_id), exc)
                return None
            self.bus.count("tiles_applied")
            self.bus.count("cells_changed", changed)
            self.bus.set_metric(f"{msg.drone_id}.update_ms", core.last_update_ms)
            return self._replan(msg.drone_id)

    def _recover_map(self, drone_id: str) -> bool:
        """Ask the mapper for the drone's current map when the core has none (rate-limited); True when
        a map arrived."""
        core = self.core(drone_id)
        period = self.cfg.map_query_s
        if core.has_map or period <= 0:
            return False
        now = time.monotonic()
        if now - self._last_query.get(drone_id, -float("inf")) < period:
            return False
        self._last_query[drone_id] = now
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
                self.bus.count("maps_recovered")
                self.bus.log.info("map of %s (version %d) from map/height", drone_id, reply.version)
                return True
        return False

    # ------------------------------------------------------------------ planning
    def _replan(self, drone_id: str) -> Outputs:
        core = self.cores[drone_id]
        result = core.plan()
        if result is None:
            return None
        self.bus.set_metric(f"{drone_id}.replan_ms", result.replan_ms)
        self.bus.set_metric(f"{drone_id}.expansions", float(result.expansions))
        if not result.changed:
            return None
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
        self._plan_seq += 1
        path = Path(
            drone_id=drone_id,
            goal_id=self._goal_ids.get(drone_id, 0),
            plan_seq=self._plan_seq,
            status=result.status,
            waypoints=result.waypoints,
            cost=result.cost,
            replan_ms=result.replan_ms,
            map_version=result.map_version,
        )
        self.bus.count("plans_published")
        return [(keys.path_key(drone_id), path)]
