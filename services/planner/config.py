"""``PlannerConfig``: the planner service's typed config (CLI options, ``--config`` file)."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.planner.costmap import CostmapConfig
from services.runtime.config import RuntimeConfig


@dataclass
class PlannerConfig:
    """D* Lite planner: from each drone's pose to its goal on its height map, replanning on map tiles."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="planner"))
    """How to join Zenoh; with --runtime.drone-id the planner serves that drone only, else every drone."""
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    """How heights become traversability (mode, flight altitude, clearance, drone radius, unknown cells)."""
    replan_on_pose: bool = True
    """Replan (and publish when the plan changes) on every pose that moves the drone to another cell."""

    def __post_init__(self) -> None:
        if not isinstance(self.costmap, CostmapConfig):
            raise ValueError(f"costmap: expected a CostmapConfig, got {type(self.costmap).__name__}")
