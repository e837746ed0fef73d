"""``vgf-planner``: the D* Lite planning service.

::

    vgf-planner --runtime.connect tcp/127.0.0.1:7447 [--runtime.drone-id d1] \\
        [--costmap.mode outdoor --costmap.flight-altitude 20] [--config planner.toml]

Prints ``ready <status key>`` once it serves; SIGINT / SIGTERM stop it cleanly.
"""

from __future__ import annotations

from common.configcli import parse_config
from services.planner.config import PlannerConfig
from services.planner.dstar import warm_up
from services.planner.node import PlannerNode
from services.runtime.service import Service


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(PlannerConfig, argv, prog="vgf-planner", description="D* Lite planner service")
    warm_up()  # load (or compile) the numba code before the first message, not on it
    with Service(cfg.runtime, configure_logging=True, handle_signals=True) as svc:
        PlannerNode(svc, cfg)
        print(f"ready {svc.status_key}", flush=True)
        svc.run()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
