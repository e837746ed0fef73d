"""The ``vgf`` command.

vgf router [--listen tcp/127.0.0.1:7447] [--connect ...] [--zenoh-config FILE]
vgf status [SERVICE [INSTANCE]] [--connect tcp/127.0.0.1:7447] [--json]
vgf up [--config deploy/vgf.toml] [--no-restart]   (router + SLAM + mapper + planner, supervised)
vgf map get|watch|prior|goal DRONE ... (query or follow a map, send a prior or goal; services.maptools)
vgf ros2 ...                         (the ROS 2 bridge over rmw_zenoh: services.ros2)
vgf replay LOG ... / vgf record OUT ... (ROS 2 bags in, MCAP out: services.logtools)
vgf view DRONE ...                   (the live 3D view in Rerun: services.view)
vgf echo ...                         (services.runtime.echo)
vgf slam|mapper|planner ...          (services.<name>.__main__:main(argv))
"""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass, field

from common.configcli import parse_config
from proto import Status
from proto.keys import STATUS_ALL
from services.runtime.config import RuntimeConfig, open_session
from services.runtime.log import setup_logging
from services.runtime.router import run_router
from services.runtime.service import get_messages

# Each command imports only its own code (deferred: a service's dependencies, onnxruntime, numba, cv2,
# cost a second of start-up and ~100 MB that ``vgf status`` or another service should not pay).


def _slam(argv: list[str]) -> int:
    from services.slam.__main__ import main  # deferred: see above

    return main(argv)


def _mapper(argv: list[str]) -> int:
    from services.mapper.__main__ import main  # deferred: see above

    return main(argv)


def _planner(argv: list[str]) -> int:
    from services.planner.__main__ import main  # deferred: see above

    return main(argv)


def _ros2(argv: list[str]) -> int:
    from services.ros2.__main__ import main  # deferred: see above

    return main(argv)


def _echo(argv: list[str]) -> int:
    from services.runtime.echo import main  # deferred: see above

    return main(argv)


def _up(argv: list[str]) -> int:
    from services.launcher import main_up  # deferred: see above

    return main_up(argv)


def _map(argv: list[str]) -> int:
    from services.maptools import main_map  # deferred: see above (matplotlib)

    return main_map(argv)


def _replay(argv: list[str]) -> int:
    from services.logtools import main_replay  # deferred: see above (rosbags)

    return main_replay(argv)


def _record(argv: list[str]) -> int:
    from services.logtools import main_record  # deferred: see above (mcap)

    return main_record(argv)


def _view(argv: list[str]) -> int:
    from services.view import main_view  # deferred: see above (rerun-sdk)

    return main_view(argv)


SERVICE_COMMANDS: dict[str, Callable[[list[str]], int]] = {
    "slam": _slam,
    "mapper": _mapper,
    "planner": _planner,
    "ros2": _ros2,
    "echo": _echo,
}
# Tools that live beside the services: command -> function taking argv.
TOOL_COMMANDS: dict[str, Callable[[list[str]], int]] = {
    "up": _up,
    "map": _map,
    "replay": _replay,
    "record": _record,
    "view": _view,
}


@dataclass
class RouterCommand:
    """``vgf router``: run a Zenoh router from Python until SIGTERM."""

    listen: list[str] = field(default_factory=list)
    """Endpoints to listen on (default: the runtime's loopback router); repeatable."""
    connect: list[str] = field(default_factory=list)
    """Other routers to connect to; repeatable."""
    zenoh_config: str = ""
    """Zenoh json5 config file (the mode is forced to router)."""
    log_level: str = "INFO"


@dataclass
class StatusCommand:
    """``vgf status``: query the status of running services."""

    service: str = field(default="*", metadata={"positional": True})
    """Service name (default: all)."""
    instance: str = field(default="*", metadata={"positional": True})
    """Instance id (default: all)."""
    connect: list[str] = field(default_factory=list)
    """Router / peer to connect to (client mode); repeatable."""
    zenoh_config: str = ""
    """Zenoh json5 file (credentials, TLS)."""
    timeout: float = 2.0
    """Seconds to wait for replies."""
    json: bool = False
    """Print one JSON object per reply."""


def _router(argv: list[str]) -> int:
    args = parse_config(RouterCommand, argv, prog="vgf router")
    setup_logging("router", None, args.log_level)
    run_router(args.listen or None, args.connect or None, args.zenoh_config or None)
    return 0


def _status(argv: list[str]) -> int:
    args = parse_config(StatusCommand, argv, prog="vgf status")
    selector = (
        STATUS_ALL
        if args.service == "*" and args.instance == "*"
        else f"vgf/status/{args.service}/{args.instance}"
    )
    cfg = RuntimeConfig(
        service="cli",
        mode="client" if args.connect else None,
        connect=args.connect or [],
        zenoh_config=args.zenoh_config or None,
    )
    session = open_session(cfg)
    try:
        replies, errors = get_messages(session, selector, Status, args.timeout)
    finally:
        session.close()
    for err in errors:
        print(f"bad reply: {err}", file=sys.stderr)
    for st in sorted(replies, key=lambda s: (s.service, s.instance)):
        if args.json:
            print(
                json.dumps(
                    {
                        "service": st.service,
                        "instance": st.instance,
                        "drone_id": st.drone_id,
                        "state": st.state,
                        "uptime_s": st.uptime_s,
                        "counters": st.counters,
                        "latency_p50_ms": st.latency_p50_ms,
                        "latency_p95_ms": st.latency_p95_ms,
                        "metrics": st.metrics,
                        "drones": st.drones,
                    }
                )
            )
        else:
            counters = " ".join(f"{k}={v}" for k, v in sorted(st.counters.items()))
            print(
                f"{st.service}/{st.instance} drone={st.drone_id or '-'} {st.state} up={st.uptime_s:.1f}s "
                f"p50={st.latency_p50_ms:.2f}ms p95={st.latency_p95_ms:.2f}ms {counters}"
            )
            if st.drones is not None:  # a shared fleet: the drones this instance serves, with versions
                served = " ".join(f"{d}@{v}" for d, v in st.drones.items())
                print(f"  serves {len(st.drones)}: {served or '-'}")
    if not replies:
        print(f"no status replies for {selector}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = ["router", "status", *TOOL_COMMANDS, *SERVICE_COMMANDS]
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        print("\ncommands: " + ", ".join(commands))
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "router":
        return _router(rest)
    if cmd == "status":
        return _status(rest)
    if cmd in TOOL_COMMANDS:
        return int(TOOL_COMMANDS[cmd](rest) or 0)
    if cmd in SERVICE_COMMANDS:
        return int(SERVICE_COMMANDS[cmd](rest) or 0)
    logging.getLogger("vgf").error("unknown command %r", cmd)
    print(f"vgf: unknown command {cmd!r}; commands: {', '.join(commands)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
