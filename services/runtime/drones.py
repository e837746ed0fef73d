"""The per-drone dispatcher every node uses: which drone a message is for, and that drone's state.

A node keeps one state per drone (SLAM: a tracker; the planner: a D* Lite core and its goal; the mapper:
a map and a pairing cache). :class:`Drones` holds them, creates one on a drone's first message, and
routes each message to the state of the drone named by its key::

    drones = Drones(lambda drone: PlannerCore(cfg), count=bus.count, log=bus.log)
    bus.subscribe(keys.any_drone("goal"), Goal, drones.route(on_goal), with_key=True)

    def on_goal(drone: str, core: PlannerCore, msg: Goal) -> Outputs: ...

The drone id is taken from the key (``vgf/<drone>/...``) and validated there, by the one rule of
:mod:`proto.keys`; nothing downstream validates it again. A key without a valid drone id, or a drone
this node does not serve (``only`` / ``allowed``), is refused: counted as ``rejected_drone_id`` and
logged (rate-limited). A message whose own ``drone_id`` differs from its key's is refused earlier, by the
bus, with :func:`check_message_drone` (counted as ``decode_errors``, docs/CONTRACTS.md).

Limits: with ``max_drones``, a new drone beyond the limit takes the place of the drone that ``evict``
picks among those held (``drones_evicted``; ``on_evict`` sees the state first), or is refused when it
picks none (``rejected_drone_id``). A node whose own core already stores the states (the mapper's
``MapperCore.drone`` creates, limits and evicts them) passes ``keep=False``: the registry then asks
``create`` on every message and holds nothing itself.

Pure: no Zenoh, no threads of its own; safe to call from several subscription threads.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Collection, Iterator
from typing import Any, Generic, TypeVar

from proto import Message, ProtoError
from proto.keys import parse_drone_key, validate_drone_id
from services.runtime.log import RateLimitedLog

S = TypeVar("S")

REJECTED = "rejected_drone_id"
"""Counter of messages refused because of their key's drone id (invalid, not served, over the limit)."""
EVICTED = "drones_evicted"
"""Counter of drones whose state was dropped to make room for a new one (``max_drones``)."""


def check_message_drone(key: str, msg: Message) -> None:
    """Raise ``ProtoError`` when ``msg`` carries a ``drone_id`` other than the drone of the per-drone
    ``key`` (a key that is not ``vgf/<drone>/...`` is not checked)."""
    drone = getattr(msg, "drone_id", None)
    if drone is None:
        return
    try:
        key_drone, _ = parse_drone_key(key)
    except ProtoError:
        return  # not a per-drone key: nothing to check
    if key_drone != drone:
        raise ProtoError(type(msg).__name__, "drone_id", f"{drone!r} does not match key {key!r}")


class Drones(Generic[S]):
    """One state per drone id, created by ``create(drone)`` on the drone's first message.

    Args:
        create: ``drone -> state``, or None to refuse the drone (the creator counts why).
        count: ``(counter, n)``: where refusals and evictions are counted (a bus's ``count``).
        log: where refusals are logged (rate-limited to one line per second and reason).
        only: serve this drone only (a node started with ``--runtime.drone-id``).
        allowed: serve only these drones (None: every valid id).
        keep: hold the states here (False: ``create`` stores them and is asked on every message).
        max_drones: most states held at once (None: no limit; only with ``keep``).
        evict: ``{drone: state} -> drone or None``: which held drone makes room for a new one
            (default: the one that was created first); None refuses the new drone.
        on_evict: ``(drone, state)`` called before an evicted state is dropped.
    """

    def __init__(
        self,
        create: Callable[[str], S | None],
        *,
        count: Callable[[str, int], Any] | None = None,
        log: logging.Logger | logging.LoggerAdapter[Any] | None = None,
        only: str | None = None,
        allowed: Collection[str] | None = None,
        keep: bool = True,
        max_drones: int | None = None,
        evict: Callable[[dict[str, S]], str | None] | None = None,
        on_evict: Callable[[str, S], Any] | None = None,
    ) -> None:
        if max_drones is not None and (max_drones < 1 or not keep):
            raise ValueError(f"max_drones must be >= 1 and needs keep=True, got {max_drones}")
        self._create = create
        self._count = count
        self._log = RateLimitedLog(log if log is not None else logging.getLogger("vgf.drones"))
        self.only = validate_drone_id(only) if only is not None else None
        self.allowed = frozenset(allowed) if allowed is not None else None
        self.keep = keep
        self.max_drones = max_drones
        self._evict = evict or (lambda states: next(iter(states), None))
        self._on_evict = on_evict
        self.states: dict[str, S] = {}
        """The states held (``keep``), in creation order."""
        self._lock = threading.Lock()

    # ------------------------------------------------------------------------------ drone ids
    def drone_of(self, key: str) -> str | None:
        """The drone of a ``vgf/<drone>/...`` key when this node serves it, else None (counted, logged)."""
        try:
            drone, _ = parse_drone_key(key)
        except ProtoError as e:
            self._refuse("bad-drone", "rejected message on %s: %s", key, e)
            return None
        if (self.only is not None and drone != self.only) or (
            self.allowed is not None and drone not in self.allowed
        ):
            self._refuse("not-served", "rejected message on %s: drone %r is not served here", key, drone)
            return None
        return drone

    def _refuse(self, topic: str, fmt: str, *args: object) -> None:
        if self._count is not None:
            self._count(REJECTED, 1)
        self._log.warning(topic, fmt, *args)

    # ------------------------------------------------------------------------------ states
    def get(self, drone: str) -> S | None:
        """The drone's state, created on first use; None when ``create`` or the limit refuses it."""
        if not self.keep:
            return self._create(drone)
        st = self.states.get(drone)
        if st is not None:
            return st
        with self._lock:
            st = self.states.get(drone)
            if st is not None:
                return st
            if self.max_drones is not None and len(self.states) >= self.max_drones and not self._make_room():
                self._refuse("full", "drone %s refused: %d drones at most", drone, self.max_drones)
                return None
            st = self._create(drone)
            if st is not None:
                self.states[drone] = st
            return st

    def _make_room(self) -> bool:
        gone = self._evict(dict(self.states))
        if gone is None or gone not in self.states:
            return False
        st = self.states.pop(gone)
        if self._on_evict is not None:
            self._on_evict(gone, st)
        if self._count is not None:
            self._count(EVICTED, 1)
        return True

    def for_key(self, key: str) -> tuple[str, S] | None:
        """``(drone, state)`` for a message on ``key``, or None when the drone is refused."""
        drone = self.drone_of(key)
        if drone is None:
            return None
        st = self.get(drone)
        return None if st is None else (drone, st)

    def route(self, fn: Callable[[str, S, Any], Any]) -> Callable[[Any, str], Any]:
        """A ``with_key=True`` subscription handler that calls ``fn(drone, state, msg)`` for the drone of
        the message's key (nothing for a refused drone)."""

        def handler(msg: Any, key: str) -> Any:
            got = self.for_key(key)
            if got is None:
                return None
            return fn(got[0], got[1], msg)

        return handler

    def pop(self, drone: str) -> S | None:
        """Drop a drone's state (handed over to another instance); the state, or None if none was held."""
        with self._lock:
            return self.states.pop(drone, None)

    # ------------------------------------------------------------------------------ mapping view
    def __contains__(self, drone: object) -> bool:
        return drone in self.states

    def __iter__(self) -> Iterator[str]:
        return iter(list(self.states))

    def __len__(self) -> int:
        return len(self.states)

    def items(self) -> list[tuple[str, S]]:
        return list(self.states.items())
