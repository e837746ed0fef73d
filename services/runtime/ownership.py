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
from collections.abc import Iterable, Mapping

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
