"""Which live instance of a service owns each drone: rendezvous hashing over the live instances.

Several instances of one service (mappers, planners) share a fleet (``--fleet.shard``). Each watches the
liveliness tokens ``vgf/alive/<service>/*`` of its service (:meth:`services.runtime.service.Service.
watch_instances`) and computes, alone, the owner of every drone by one rule over the instances it sees
alive:

* a drone pinned by ``--fleet.assign DRONE=INSTANCE`` is owned by that instance while it is alive;
* otherwise by the live instance with the highest score ``blake2b(instance + "\\0" + drone)`` (the first
  8 bytes, big-endian; ties, which need a 64-bit collision, go to the smaller name): highest random weight,
  or rendezvous, hashing.

So a drone has exactly one owner among any set of instances, and when an instance joins or leaves only
the drones it gains or loses move (about 1/n of them), never the others. Two instances agree as soon as
they see the same tokens; Zenoh propagates a token's appearance and disappearance to every session in
the network in milliseconds on a LAN (a process that dies closes its sockets; a machine that vanishes is
noticed when the Zenoh lease expires, 10 s by default). In the window where two views differ, the node's
handoff (the new owner asks the old one for the drone's state, which releases it: see the mapper and the
planner nodes) keeps a drone from being served twice.

Pure: no Zenoh, no threads; thread-safe.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from proto import ProtoError
from proto.keys import parse_drone_key

NOT_OWNED = "not_owned"
"""Counter of messages for a drone that another live instance owns (refused before decoding)."""


def score(instance: str, drone: str) -> int:
    """The rendezvous weight of ``instance`` for ``drone``: a 64-bit integer."""
    h = hashlib.blake2b(f"{instance}\0{drone}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "big")


def rendezvous_owner(
    drone: str, instances: Iterable[str], assign: Mapping[str, str] | None = None
) -> str | None:
    """The owner of ``drone`` among the live ``instances`` (module docstring); None when there is none."""
    live = set(instances)
    if not live:
        return None
    pinned = (assign or {}).get(drone)
    if pinned is not None and pinned in live:
        return pinned
    return min(live, key=lambda i: (-score(i, drone), i))


class Ownership:
    """This instance's view of who owns which drone.

    Args:
        me: this instance's name (always counted alive: it is).
        assign: ``{drone: instance}`` pins (``FleetConfig.assign``).
    """

    def __init__(self, me: str, assign: Mapping[str, str] | None = None) -> None:
        self.me = me
        self.assign = dict(assign or {})
        self._members: frozenset[str] = frozenset({me})
        self._lock = threading.Lock()
        self.generation = 0
        """Bumped at every change of the members."""

    @property
    def members(self) -> frozenset[str]:
        """The live instances this instance sees, itself included."""
        return self._members

    def update(self, members: Iterable[str]) -> bool:
        """Set the live instances (this one is always among them); True when they changed."""
        new = frozenset(members) | {self.me}
        with self._lock:
            if new == self._members:
                return False
            self._members = new
            self.generation += 1
            return True

    def owner(self, drone: str) -> str | None:
        return rendezvous_owner(drone, self._members, self.assign)

    def owns(self, drone: str) -> bool:
        return self.owner(drone) == self.me

    def accepts_key(self, key: str) -> bool:
        """False for a ``vgf/<drone>/...`` key of a drone another instance owns; True otherwise (keys
        that name no drone are not this rule's to refuse)."""
        try:
            drone, _ = parse_drone_key(key)
        except ProtoError:
            return True
        return self.owns(drone)

    def share(self, drones: Iterable[str]) -> dict[str, list[str]]:
        """``{instance: [drones]}`` of ``drones`` over the current members (for logs and status)."""
        out: dict[str, list[str]] = {m: [] for m in sorted(self._members)}
        for d in drones:
            o = self.owner(d)
            if o is not None:
                out[o].append(d)
        return out


FENCE_S = 10.0
"""How long a drone this instance released stays refused while its view of the instances has not changed
(the instance it released to may not show here yet); Zenoh's default lease, the longest a token lags."""


class FleetShare:
    """A node's share of the fleet on a bus: the ownership view, the key filter, the handoff fence.

    ``FleetShare(bus, cfg, "mapper")`` watches the service's instances (``bus.watch_instances``), sets
    ``bus.key_filter`` so that messages of drones other instances own are refused on arrival
    (``not_owned``), and keeps the drones this instance handed over (:meth:`release`) refused until its view
    of the instances changes (or :data:`FENCE_S` passes): the new owner may have asked before this instance
    saw it join. ``on_change(members)`` callbacks run after every change of the view.

    Args:
        bus: the node's bus (``Service`` or ``FakeBus``).
        cfg: ``services.runtime.config.FleetConfig``.
        service: whose instances share the fleet (the node's own service).
        clock: monotonic seconds.
    """

    def __init__(self, bus: Any, cfg: Any, service: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.cfg = cfg
        self.service = service
        self.own = Ownership(bus.instance, cfg.assignments())
        self.clock = clock
        self._released: dict[str, tuple[str, int, float]] = {}
        self._lock = threading.Lock()
        self.on_change: list[Callable[[frozenset[str]], Any]] = []
        self.known: set[str] = set()
        """Drone ids heard of (:meth:`track`)."""
        self._owned: set[str] = set()
        self._order = threading.RLock()
        self._on_gain: list[Callable[[str], Any]] = []
        self._on_lose: list[Callable[[str], Any]] = []
        bus.key_filter = self.accepts_key
        bus.watch_instances(service, self._on_members)

    @property
    def me(self) -> str:
        return self.own.me

    def _on_members(self, members: frozenset[str]) -> None:
        if not self.own.update(members):
            return
        with self._lock:
            gen = self.own.generation
            self._released = {d: r for d, r in self._released.items() if r[1] == gen}
        self.bus.count("fleet_changes")
        self.bus.set_metric("fleet_instances", float(len(self.own.members)))
        self.bus.log.info("%s instances now %s", self.service, sorted(self.own.members))
        for fn in list(self.on_change):
            fn(self.own.members)
        self._recompute()

    # --------------------------------------------------------------------------- owned drones
    def watch_owned(self, on_gain: Callable[[str], Any], on_lose: Callable[[str], Any]) -> None:
        """Call ``on_gain(drone)`` for every drone heard of (:meth:`track`) that this instance comes to
        own, and ``on_lose(drone)`` when it stops owning one (an instance joined, a pin's instance came
        back); the caller subscribes to the owned drones' keys there (``FleetConfig.subscribe="owned"``).
        Called from the thread of :meth:`track` or of the view change, never a Zenoh thread."""
        self._on_gain.append(on_gain)
        self._on_lose.append(on_lose)
        self._recompute()

    def track(self, drone: str) -> None:
        """A drone was heard of (from a thread of the bus, not a Zenoh callback): learn it, and when this
        instance owns it, gain it (:meth:`watch_owned`)."""
        if drone in self.known:
            return
        with self._lock:
            self.known.add(drone)
        self._recompute()

    def _recompute(self) -> None:
        with self._order:  # one recompute at a time: a gain and a loss of one drone never cross
            with self._lock:
                now = {d for d in self.known if self.own.owns(d)}
                gained, lost = now - self._owned, self._owned - now
                self._owned = now
            for d in sorted(lost):
                for fn in list(self._on_lose):
                    fn(d)
            for d in sorted(gained):
                for fn in list(self._on_gain):
                    fn(d)

    def serves(self, drone: str) -> bool:
        """Whether this instance serves ``drone`` now: it owns it by the rule and has not just released it."""
        if not self.own.owns(drone):
            return False
        with self._lock:
            r = self._released.get(drone)
            if r is None:
                return True
            if r[1] != self.own.generation or self.clock() - r[2] > FENCE_S:
                del self._released[drone]
                return True
            return False

    def accepts_key(self, key: str) -> bool:
        """The bus key filter: False for a ``vgf/<drone>/...`` key of a drone this instance does not serve."""
        try:
            drone, _ = parse_drone_key(key)
        except ProtoError:
            return True
        return self.serves(drone)

    def release(self, drone: str, to: str) -> None:
        """``drone`` was handed over to instance ``to``: refuse its messages (the fence above)."""
        with self._lock:
            self._released[drone] = (to, self.own.generation, self.clock())
        self.bus.count("handoffs_out")
        self.bus.log.info("drone %s handed over to %s/%s", drone, self.service, to)

    def handoff_params(self) -> str:
        """The selector parameters of a takeover query (``handoff=<this instance>``)."""
        return f"{HANDOFF_PARAM}={self.me}"


HANDOFF_PARAM = "handoff"
"""Selector parameter of a takeover query: ``vgf/<drone>/map/height?handoff=<new owner>`` (and
``plan/goal``): the instance holding the drone answers with its state and releases the drone."""


def handoff_requester(params: Mapping[str, str], me: str) -> str | None:
    """The instance asking to take a drone over (a query's ``handoff`` parameter), when it is not ``me``."""
    who = params.get(HANDOFF_PARAM)
    return who if who and who != me else None
