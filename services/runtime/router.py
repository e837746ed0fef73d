"""A Zenoh router run from Python (no ``zenohd`` binary needed)."""

from __future__ import annotations

import json
import logging
import signal
import threading
from typing import Any

import zenoh

from services.runtime.config import DEFAULT_ROUTER, apply_transport_limits

log = logging.getLogger("vgf.router")


def router_config(
    listen: list[str] | None = None, connect: list[str] | None = None, config_file: str | None = None
):
    """Router-mode ``zenoh.Config``: multicast scouting off, listening on ``listen`` (default local), with
    the runtime's transport limit (:func:`services.runtime.config.apply_transport_limits`)."""
    conf = apply_transport_limits(zenoh.Config.from_file(config_file) if config_file else zenoh.Config())
    conf.insert_json5("mode", '"router"')
    if not config_file:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/shared_memory/enabled", "false")
    if listen or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen or [DEFAULT_ROUTER])))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def config_endpoints(conf, key: str, mode: str = "router") -> list[str]:
    """The endpoints ``conf`` holds under ``key`` (``listen/endpoints``, ``connect/endpoints``) for ``mode``.

    Zenoh accepts a list or a per-mode object (``{router: [...], peer: [...]}``) there.
    """
    try:
        value = json.loads(conf.get_json(key))
    except Exception:  # noqa: BLE001 - absent or unreadable: nothing to report
        return []
    if isinstance(value, dict):
        value = value.get(mode) or []
    return [str(e) for e in value] if isinstance(value, list) else []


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
    conf = router_config(listen, connect, config_file)
    listening = config_endpoints(conf, "listen/endpoints")
    connecting = config_endpoints(conf, "connect/endpoints")
    session = zenoh.open(conf)
    try:
        log.info(
            "zenoh router %s listening on %s%s%s",
            session.zid(),
            ", ".join(listening) or "nothing",
            f", connecting to {', '.join(connecting)}" if connecting else "",
            f" (config {config_file})" if config_file else "",
        )
        print(f"router ready {session.zid()}", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        log.info("router closed")
