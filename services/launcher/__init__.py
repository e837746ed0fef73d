"""``vgf up``: a Zenoh router and the three services as separate processes, from one config.

::

    vgf up                                   # router on tcp/127.0.0.1:7447, slam (drone d1), mapper, planner
    vgf up --config deploy/vgf.toml          # the same from a file (the compose files run these commands)
    vgf up --print-commands                  # show the command of every process and exit
    vgf up --no-restart                      # report exits only; a dead router stops everything

The launcher starts the router (``vgf router``), waits until it accepts connections, then starts each
service (``vgf slam|mapper|planner``, Zenoh client mode, connected to the router) with its stdout and
stderr in ``<log_dir>/<service>.log``, and waits until every service's liveliness token
(``vgf/alive/<service>/<instance>``) is present. It prints the status of each service (from its
``vgf/status/...`` queryable), and then supervises (``restart = true``, the default; ``--no-restart``
turns it off):

* a service whose process exits is restarted after a backoff (``restart_backoff_s``, doubled for each
  restart of that process within ``restart_window_s``, at most ``restart_backoff_max_s``); every
  restart is counted (the ``restarts`` column of the status table) and logged;
* the router, when it exits, is restarted on the same endpoint; the services stay up and reconnect by
  themselves (a Zenoh client session retries its router, every 1 s to 4 s: their liveliness tokens
  and subscriptions come back without a restart); services that exit while the router is down are
  restarted once it listens again;
* a process that exits more than ``max_restarts`` times within ``restart_window_s`` is given up on:
  the launcher logs why (with the tail of its log), stops everything and ``vgf up`` exits with 1.

With ``restart = false`` an exited service is only reported, and a dead router stops everything
(exit 1). A service whose token disappears while its process runs (e.g. while the router is down) is
reported; one whose token stays away ``ready_timeout_s`` with the router up (a session that does not
reconnect) is killed, and restarted as above. SIGINT / SIGTERM stop everything cleanly: each service
gets SIGTERM, then SIGKILL after ``stop_timeout_s``; the router goes last.

:class:`Launcher` is the same machinery as a Python object (tests, ``pipeline.demo``, ``bench/loop.py``):
:meth:`Launcher.start` starts the supervisor thread once everything is alive, :meth:`Launcher.stop`
ends it before stopping the processes, and :attr:`Launcher.failure` says why it gave up.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading

from common.configcli import parse_config
from services.launcher.config import (
    ROOT,
    SERVICES,
    LauncherConfig,
    instance_name,
    port_open,
    python_argv,
    router_argv,
    service_argv,
)
from services.launcher.process import Child, LaunchError
from services.launcher.supervisor import SUPERVISE_PERIOD_S, Launcher

__all__ = [
    "ROOT",
    "SERVICES",
    "SUPERVISE_PERIOD_S",
    "Child",
    "LaunchError",
    "Launcher",
    "LauncherConfig",
    "instance_name",
    "main_up",
    "port_open",
    "python_argv",
    "router_argv",
    "service_argv",
]


def main_up(argv: list[str] | None = None) -> int:
    """``vgf up``: start everything, print the status, supervise until SIGINT / SIGTERM, stop cleanly.

    Exit status 0 after a signal, 1 when a process did not start or the supervisor gave up."""
    cfg = parse_config(LauncherConfig, argv, prog="vgf up", description=__doc__.split("\n\n")[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if cfg.print_commands:
        if cfg.router:
            print(json.dumps(router_argv(cfg)))
        for s in cfg.services:
            print(json.dumps(service_argv(cfg, s)))
        return 0
    launcher = Launcher(cfg)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        try:
            launcher.start()
        except LaunchError as e:
            print(f"vgf up: {e}", file=sys.stderr)
            rc = 1
        else:
            print(launcher.status_table(), flush=True)
            restart = (
                f"restart on, at most {cfg.max_restarts} per process within {cfg.restart_window_s:g} s"
                if cfg.restart
                else "restart off"
            )
            print(
                f"vgf up: {len(cfg.services)} services alive on {cfg.endpoint}; logs in {cfg.log_dir}/; "
                f"{restart} (Ctrl-C stops everything)",
                flush=True,
            )
            launcher.watch(stop)
            if launcher.failure is not None:
                print(launcher.status_table(), flush=True)
                print(f"vgf up: gave up: {launcher.failure}", file=sys.stderr, flush=True)
                rc = 1
    finally:
        codes = launcher.stop()
        for sig, h in previous.items():
            signal.signal(sig, h)
        if codes:
            print("stopped: " + ", ".join(f"{n}={c}" for n, c in codes.items()), flush=True)
    return rc
