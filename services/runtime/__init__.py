"""The one Zenoh service runtime shared by every service (see docs/CONTRACTS.md, "Service runtime").

Public API: ``RuntimeConfig``, ``open_session``, ``zenoh_config``, ``Service``, ``BaseBus`` (the bus
interface), ``FakeBus`` (``services.runtime.testing``), ``setup_logging``, ``run_router``.
"""

from services.runtime.bus import BaseBus, Outputs
from services.runtime.config import DEFAULT_ROUTER, RuntimeConfig, open_session, zenoh_config
from services.runtime.log import setup_logging
from services.runtime.router import run_router
from services.runtime.service import Service, Subscription, get_messages

__all__ = [
    "DEFAULT_ROUTER",
    "BaseBus",
    "Outputs",
    "RuntimeConfig",
    "Service",
    "Subscription",
    "get_messages",
    "open_session",
    "run_router",
    "setup_logging",
    "zenoh_config",
]
