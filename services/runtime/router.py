"""A Zenoh router run from Python (no ``zenohd`` binary needed)."""

from __future__ import annotations

import json
import logging
import signal
import threading
from typing import Any

import zenoh

from services.runtime.config import DEFAULT_ROUTER

log = logging.getLogger("vgf.router")


def router_config(
    listen: list[str] | None = None, connect: list[str] | None = None, config_file: str | None = None
):
    """Router-mode ``zenoh.Config``: multicast scouting off, listening on ``listen`` (default local)."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    if not config_file:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if listen or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen or [DEFAULT_ROUTER])))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def run_router(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Run a router until SIGINT / SIGTERM (or ``stop`` is set), then close it."""
    stop = stop or threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    session = zenoh.open(router_config(listen, connect, config_file))
    try:
        log.info("zenoh router %s listening on %s", session.zid(), listen or [DEFAULT_ROUTER])
        print(f"router ready {session.zid()}", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        log.info("router closed")
