"""``PlannerConfig``: the planner service's typed config (CLI options, ``--config`` file)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.planner.costmap import CostmapConfig
from services.runtime.config import FleetConfig, RuntimeConfig


@dataclass
class PlannerConfig:
    """D* Lite planner: from each drone's pose to its goal on its height map, replanning on map tiles."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="planner"))
    """How to join Zenoh; with --runtime.drone-id the planner serves that drone only, else every drone."""
    fleet: FleetConfig = field(default_factory=FleetConfig)
    """How several planner instances share the drones (--fleet.shard: rendezvous hashing over the live
    planners; a drone's goal moves with it to its new owner)."""
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    """How heights become traversability (mode, flight altitude, clearance, drone radius, unknown cells)."""
    replan_on_pose: bool = True
    """Replan (and publish when the plan changes) on every pose that moves the drone to another cell."""
    map_query_s: float = 5.0
    """While a drone has a goal or pose but no map (a planner started after the mapper, e.g. a restart),
    ask the mapper's ``map/height`` for the whole current map at most this often (seconds); 0 = never."""
    map_query_timeout_s: float = 1.0
    """How long one such query waits for the mapper's reply (seconds)."""
    state_dir: str = ""
    """Folder where each drone's goal is saved (goals.json) and reloaded at start, so a restarted planner
    plans again without the client's help; empty = goals live in memory only."""
    goal_min_interval_s: float = 0.2
    """A new goal (another goal_id or place) for a drone sooner than this after the last one is refused
    (``goals_rate_limited``; the client re-sends it until a Path names it); 0 = no limit."""

    def __post_init__(self) -> None:
        for name in ("map_query_s", "map_query_timeout_s", "goal_min_interval_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.costmap, CostmapConfig):
            raise ValueError(f"costmap: expected a CostmapConfig, got {type(self.costmap).__name__}")
