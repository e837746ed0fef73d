"""``vgf-slam``: the SLAM node.

    vgf-slam run [--runtime.drone-id d1] [--runtime.connect tcp/127.0.0.1:7447] [--config FILE]

(The offline annotation of datasets with the same core is ``vgf-annotate``, :mod:`pipeline.annotate`.)

``run`` is the default verb: ``vgf-slam --runtime.drone-id d1`` starts the node.
"""

from __future__ import annotations

import sys

from common.configcli import parse_config
from services.runtime.service import Service
from services.slam.config import SlamNodeConfig
from services.slam.node import SlamNode


def run(argv: list[str] | None = None) -> int:
    cfg = parse_config(
        SlamNodeConfig, argv, prog="vgf-slam run", description="SLAM keypoints from camera frames"
    )
    with Service(cfg.runtime, configure_logging=True, handle_signals=True) as svc:
        SlamNode(svc, cfg)
        print(f"ready {svc.status_key}", flush=True)
        svc.run()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "run":
        argv = argv[1:]
    if argv and argv[0] in ("-h", "--help") and len(argv) == 1:
        print(__doc__)
    return run(argv)


if __name__ == "__main__":
    raise SystemExit(main())
