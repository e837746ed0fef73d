"""``vgf up``'s config and the command line of every process it starts (``--print-commands``)."""

from __future__ import annotations

import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

SERVICES = ("slam", "mapper", "planner")
"""The services ``vgf up`` runs, in start order."""
ROOT = Path(__file__).resolve().parents[2]


@dataclass
class LauncherConfig:
    """``vgf up``: a Zenoh router and the SLAM, mapper and planner services, each its own process."""

    drone: str = "d1"
    """Drone id the SLAM service serves (the mapper and the planner serve every drone)."""
    router: bool = True
    """Start a Zenoh router (``vgf router``); off = join the router already running at ``endpoint``."""
    endpoint: str = "tcp/127.0.0.1:7447"
    """The router's endpoint: where it listens and where every service connects."""
    router_config: str = ""
    """Zenoh json5 file for the router (e.g. deploy/zenoh/secure/ground.json5); empty = safe default."""
    zenoh_config: str = ""
    """Zenoh json5 file for the services and the launcher's own session (credentials, TLS); empty = none."""
    services: list[str] = field(default_factory=lambda: list(SERVICES))
    """Services to run, of slam, mapper, planner."""
    slam: list[str] = field(default_factory=list)
    """Extra options for ``vgf slam`` (e.g. ["--tracker.n-features", "1000"])."""
    mapper: list[str] = field(default_factory=list)
    """Extra options for ``vgf mapper`` (e.g. ["--model", "models/vgfnet_lite.onnx", "--state-dir", "x"])."""
    planner: list[str] = field(default_factory=list)
    """Extra options for ``vgf planner`` (e.g. ["--costmap.flight-altitude", "20"])."""
    state_dir: str = ""
    """Folder for what the services keep across restarts: the mapper's maps (<state_dir>/mapper) and the
    planner's goals (<state_dir>/planner), unless their own options set --state-dir; empty = none."""
    log_dir: str = "runs/logs"
    """Folder for one log file per process (<name>.log, appended)."""
    ready_timeout_s: float = 120.0
    """Seconds to wait for the router and for each service's liveliness token."""
    stop_timeout_s: float = 5.0
    """Seconds between SIGTERM and SIGKILL when stopping a process."""
    restart: bool = True
    """Restart a process (service or router) that exits while the launcher runs; off = report it only
    (and stop everything when the router exits)."""
    max_restarts: int = 5
    """Give up (stop everything, exit 1) when one process exits again after this many restarts within
    ``restart_window_s``."""
    restart_window_s: float = 60.0
    """The window, seconds, over which ``max_restarts`` counts restarts (and the backoff doubles)."""
    restart_backoff_s: float = 0.5
    """Seconds between an exit and the restart, doubled for each earlier restart within the window."""
    restart_backoff_max_s: float = 10.0
    """The longest backoff, seconds."""
    status_interval_s: float = 0.0
    """Print every service's status this often (seconds); 0 = only at start and on changes."""
    print_commands: bool = False
    """Print the command line of every process and exit."""

    def __post_init__(self) -> None:
        bad = [s for s in self.services if s not in SERVICES]
        if bad:
            raise ValueError(f"LauncherConfig.services: unknown {bad}; choose from {list(SERVICES)}")
        if "/" not in self.endpoint:
            raise ValueError(f"LauncherConfig.endpoint looks like tcp/host:port, got {self.endpoint!r}")
        for name in ("ready_timeout_s", "stop_timeout_s", "restart_window_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"LauncherConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_restarts", "restart_backoff_s", "restart_backoff_max_s", "status_interval_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"LauncherConfig.{name} must be >= 0, got {getattr(self, name)}")


def instance_name(service: str, drone: str) -> str:
    """The instance id the launcher gives a service (``slam-<drone>``, ``mapper``, ``planner``)."""
    return f"slam-{drone}" if service == "slam" else service


def router_argv(cfg: LauncherConfig) -> list[str]:
    """``vgf router ...`` as the launcher runs it."""
    argv = ["vgf", "router"]
    if cfg.router_config:
        argv += ["--zenoh-config", cfg.router_config]
    argv += ["--listen", cfg.endpoint]
    return argv


def service_argv(cfg: LauncherConfig, service: str) -> list[str]:
    """``vgf <service> ...`` as the launcher runs it (the docker-compose commands are these)."""
    if service not in SERVICES:
        raise ValueError(f"unknown service {service!r}")
    argv = ["vgf", service, "--runtime.mode", "client", "--runtime.connect", cfg.endpoint]
    argv += ["--runtime.instance", instance_name(service, cfg.drone)]
    if service == "slam":
        argv += ["--runtime.drone-id", cfg.drone]
    if cfg.zenoh_config:
        argv += ["--runtime.zenoh-config", cfg.zenoh_config]
    extra = list(getattr(cfg, service))
    if cfg.state_dir and service in ("mapper", "planner") and "--state-dir" not in extra:
        argv += ["--state-dir", f"{cfg.state_dir.rstrip('/')}/{service}"]
    argv += extra
    return argv


def python_argv(argv: list[str], python: str = sys.executable) -> list[str]:
    """A ``vgf ...`` command as ``python -m services.cli ...`` (no console script needed)."""
    assert argv[0] == "vgf"
    return [python, "-m", "services.cli", *argv[1:]]


def _host_port(endpoint: str) -> tuple[str, int] | None:
    """``("127.0.0.1", 7447)`` of ``tcp/127.0.0.1:7447`` (None for forms we cannot probe)."""
    try:
        proto, addr = endpoint.split("/", 1)
        host, port = addr.rsplit(":", 1)
        host = host.strip("[]")
        if host in ("0.0.0.0", "::"):
            host = "127.0.0.1"
        return host, int(port.split("#")[0])
    except ValueError:
        return None


def port_open(endpoint: str, timeout: float = 0.5) -> bool:
    """Whether something accepts TCP connections at the endpoint's host and port."""
    hp = _host_port(endpoint)
    if hp is None:
        return False
    try:
        with socket.create_connection(hp, timeout=timeout):
            return True
    except OSError:
        return False
