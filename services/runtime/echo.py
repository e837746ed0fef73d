"""A tiny service that republishes every valid message it receives (tests, demos, wire checks).

    python -m services.runtime.echo --runtime.connect tcp/127.0.0.1:7447 \\
        --in-key vgf/d1/pose --out-key vgf/d1/echo
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common.configcli import parse_config
from proto import Message
from services.runtime.bus import Outputs
from services.runtime.config import RuntimeConfig
from services.runtime.service import Service


@dataclass
class EchoConfig:
    """Echo every valid message from one key expression to another key."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="echo"))
    """How to join Zenoh."""
    in_key: str = "vgf/test/echo/in"
    """Key expression to subscribe to."""
    out_key: str = "vgf/test/echo/out"
    """Key to republish on."""
    latest_only: bool = False
    """Keep only the newest message instead of a FIFO."""
    raw: bool = False
    """Forward the payload bytes without decoding (transport benchmarks)."""


def echo_handler(out_key: str):
    """Pure core: a message in, the same message out on ``out_key``."""

    def handle(msg: Message) -> Outputs:
        return [(out_key, msg)]

    return handle


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(EchoConfig, argv, prog="vgf echo")
    with Service(cfg.runtime, configure_logging=True, handle_signals=True) as svc:
        if cfg.raw:
            svc.subscribe(cfg.in_key, None, lambda data: svc.publish_raw(cfg.out_key, data))
        else:
            svc.subscribe(cfg.in_key, Message, echo_handler(cfg.out_key), latest_only=cfg.latest_only)
        print(f"ready {svc.status_key}", flush=True)
        svc.run()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
