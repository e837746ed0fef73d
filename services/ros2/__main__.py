"""``vgf ros2``: the ROS 2 bridge over rmw_zenoh (no ROS install needed; see docs/ROS2.md).

::

    vgf ros2 --runtime.connect tcp/127.0.0.1:7447 --runtime.drone-id d1 \\
        [--domain-id 0] [--topics.image camera/image_raw] [--camera.pose-frame base --camera.pitch-deg 30] \\
        [--flight-altitude 20] [--config ros2.toml]

Prints ``ready <status key>`` once it serves; SIGINT / SIGTERM stop it cleanly.
"""

from __future__ import annotations

import zenoh

from common.configcli import parse_config
from services.ros2.config import Ros2Config
from services.ros2.node import Ros2Node
from services.runtime.config import RuntimeConfig, zenoh_config
from services.runtime.log import setup_logging
from services.runtime.service import Service


def open_bridge_session(cfg: RuntimeConfig) -> zenoh.Session:
    """The runtime's session (:func:`services.runtime.config.zenoh_config`) with timestamping on, which
    the advanced publishers of the transient-local map topics need (rmw_zenoh's own session config has
    it on too)."""
    conf = zenoh_config(cfg)
    conf.insert_json5("timestamping/enabled", "true")
    return zenoh.open(conf)


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(
        Ros2Config,
        argv,
        prog="vgf ros2",
        description="ROS 2 bridge over rmw_zenoh (maps, path, keypoints out; images, poses, goals in)",
    )
    setup_logging(cfg.runtime.service, cfg.runtime.drone_id, cfg.runtime.log_level)
    session = open_bridge_session(cfg.runtime)
    try:
        with Service(cfg.runtime, session=session, handle_signals=True) as svc:
            node = Ros2Node(svc, cfg)
            print(f"ready {svc.status_key}", flush=True)
            try:
                svc.run()
            finally:
                node.close()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
