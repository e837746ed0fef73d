"""Runtime configuration and Zenoh session opening with a safe default."""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field
from typing import Literal

import zenoh

from proto.keys import id_from, validate_drone_id, validate_name
from proto.limits import TRANSPORT_MAX_MESSAGE_BYTES

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
"""Where ``vgf router`` listens by default and where services connect by default."""
ZENOH_CONFIG_ENV = "ZENOH_CONFIG"
RX_MAX_MESSAGE_KEY = "transport/link/rx/max_message_size"
"""Zenoh's receive-side limit on a reassembled (fragmented) message, bytes; Zenoh's default is 1 GiB."""
MODES = ("peer", "client", "router")


def default_instance() -> str:
    """``<host>-<pid>`` reduced to the id alphabet."""
    return f"{id_from(socket.gethostname(), 'host', 40)}-{os.getpid()}"


@dataclass
class RuntimeConfig:
    """How a service joins the Zenoh network and names itself."""

    service: str = "service"
    """Service name, used in keys (vgf/status/<service>/<instance>) and logs."""
    instance: str = ""
    """Instance id; empty = <host>-<pid>."""
    drone_id: str | None = None
    """The drone this instance serves; unset for a service that serves many drones."""
    zenoh_config: str | None = None
    """Zenoh json5 config file; unset = the ZENOH_CONFIG environment variable, else the safe default."""
    mode: str | None = None
    """Zenoh mode: peer, client or router (overrides the file; default peer)."""
    connect: list[str] = field(default_factory=list)
    """Endpoints to connect to, e.g. tcp/127.0.0.1:7447 (overrides the file; default the local router)."""
    listen: list[str] = field(default_factory=list)
    """Endpoints to listen on (overrides the file; default tcp/127.0.0.1:0, a free loopback port)."""
    log_level: str = "INFO"
    """Python logging level."""

    def __post_init__(self) -> None:
        validate_name(self.service, "service")
        if not self.instance:
            self.instance = default_instance()
        validate_name(self.instance, "instance")
        if self.drone_id is not None:
            validate_drone_id(self.drone_id)
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"RuntimeConfig.mode: {self.mode!r} is not one of {MODES}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = [v for v in value.split(",") if v]
                setattr(self, name, value)
            if not all(isinstance(e, str) and "/" in e for e in value):
                raise ValueError(f"RuntimeConfig.{name}: endpoints look like tcp/host:port, got {value!r}")


@dataclass
class FleetConfig:
    """How several instances of one service share a fleet of drones (docs/SCALING.md).

    With ``shard`` on, every instance watches the liveliness tokens ``vgf/alive/<service>/*`` of its
    service and serves exactly the drones it owns by rendezvous hashing of the drone id over the live
    instances (:mod:`services.runtime.ownership`); ``assign`` pins drones to instances by name.
    """

    shard: bool = False
    """Share the drones with the other live instances of this service (rendezvous hashing over their
    liveliness tokens); off = this instance serves every drone that reaches it."""
    assign: list[str] = field(default_factory=list)
    """DRONE=INSTANCE entries that pin a drone to an instance while that instance lives (the hash
    decides while it does not)."""
    handoff_timeout_s: float = 1.0
    """How long a new owner waits for the old owner's reply when it takes a drone over (seconds)."""
    subscribe: Literal["all", "owned"] = "all"
    """all: subscribe to every drone's high-rate streams and refuse the others' on arrival (simple; each
    instance receives the whole fleet's traffic); owned: subscribe to the drones this instance owns
    only, learning drone ids from the low-rate stream every client sends first and re-sends (the
    mapper: priors; the planner: goals), so Zenoh forwards each drone's frames to its owner alone."""

    def __post_init__(self) -> None:
        if isinstance(self.assign, str):
            self.assign = [a for a in self.assign.split(",") if a]
        for a in self.assign:
            drone, sep, inst = a.partition("=")
            if not sep:
                raise ValueError(f"FleetConfig.assign entries are DRONE=INSTANCE, got {a!r}")
            validate_drone_id(drone)
            validate_name(inst, "instance")
        if self.subscribe not in ("all", "owned"):
            raise ValueError(f"FleetConfig.subscribe must be 'all' or 'owned', got {self.subscribe!r}")
        if not (self.handoff_timeout_s > 0):
            raise ValueError(f"FleetConfig.handoff_timeout_s must be > 0, got {self.handoff_timeout_s}")

    def assignments(self) -> dict[str, str]:
        """``{drone: instance}`` of :attr:`assign`."""
        return dict(a.partition("=")[::2] for a in self.assign)


def zenoh_config(cfg: RuntimeConfig) -> zenoh.Config:
    """Build the ``zenoh.Config`` for ``cfg``.

    With a config file (``cfg.zenoh_config`` or ``$ZENOH_CONFIG``) the file is the base and only the fields
    set in ``cfg`` (mode, connect, listen) override it. Without one the safe default applies: peer mode,
    multicast scouting off, listen on a free loopback port and, unless ``connect`` or ``listen`` is given,
    connect to the local router at ``tcp/127.0.0.1:7447``. Nothing leaves the machine unless configured to.
    Both ways the transport limit of :func:`apply_transport_limits` applies unless the file sets its own.
    The safe default also turns Zenoh's shared memory off: a message passed through it is not
    reassembled by the transport, so the limit would not hold for a sender on the same host.
    """
    path = cfg.zenoh_config or os.environ.get(ZENOH_CONFIG_ENV) or None
    if path:
        conf = apply_transport_limits(zenoh.Config.from_file(path))
    else:
        conf = apply_transport_limits(zenoh.Config())
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/shared_memory/enabled", "false")
        conf.insert_json5("mode", json.dumps(cfg.mode or "peer"))
        mode = cfg.mode or "peer"
        if not cfg.connect and not cfg.listen and mode != "router":
            conf.insert_json5("connect/endpoints", json.dumps([DEFAULT_ROUTER]))
        if not cfg.listen and mode == "peer":
            conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if cfg.mode is not None:
        conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    return conf


_ZENOH_DEFAULT_RX_MAX: int | None = None


def apply_transport_limits(conf: zenoh.Config) -> zenoh.Config:
    """Limit the messages Zenoh reassembles to :data:`proto.limits.TRANSPORT_MAX_MESSAGE_BYTES`.

    Sets ``transport/link/rx/max_message_size`` (Zenoh drops a larger fragmented message while it
    arrives, before it is held in memory, and keeps the link), unless ``conf`` already holds a value
    other than Zenoh's built-in default (1 GiB): a config file that sets its own limit keeps it. A
    file that wants exactly 1 GiB cannot be told from one that says nothing; it gets this limit.
    Returns ``conf``, changed in place.
    """
    global _ZENOH_DEFAULT_RX_MAX
    if _ZENOH_DEFAULT_RX_MAX is None:
        _ZENOH_DEFAULT_RX_MAX = int(json.loads(zenoh.Config().get_json(RX_MAX_MESSAGE_KEY)))
    current = int(json.loads(conf.get_json(RX_MAX_MESSAGE_KEY)))
    if current == _ZENOH_DEFAULT_RX_MAX:
        conf.insert_json5(RX_MAX_MESSAGE_KEY, str(TRANSPORT_MAX_MESSAGE_BYTES))
    return conf


def open_session(cfg: RuntimeConfig) -> zenoh.Session:
    """Open a Zenoh session for ``cfg`` (see :func:`zenoh_config`)."""
    return zenoh.open(zenoh_config(cfg))
