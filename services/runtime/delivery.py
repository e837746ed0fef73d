"""How each stream is put on Zenoh, and re-sending state until it is confirmed.

Two kinds of streams (``proto/README.md``, section "Delivery"):

* **droppable** (camera frames, poses): the newest supersedes the rest, so a put may drop under
  congestion (Zenoh's ``CongestionControl.DROP``) rather than stall the camera;
* **state** (priors, goals, map tiles, paths, keypoints, map info): put reliably with
  ``CongestionControl.BLOCK``, so a congested link slows the sender instead of losing the message. Zenoh
  drops a large fragmented message under DROP without an error anywhere (about 1 put in 25 of a 2 MiB
  prior with the services running; 0 of about 400 with BLOCK).

Even a reliable put can meet no subscriber (a service restarting), so a client keeps what it put until
the receiver confirms it: :class:`Unconfirmed` re-sends each pending item every ``period_s`` until
:meth:`Unconfirmed.confirm` (the mapper's ``MapInfo`` names the prior it holds; a ``Path`` names the
goal it leads to).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from proto import keys

DROPPABLE_STREAMS = frozenset({"frame", "pose"})
"""Streams whose puts may be dropped under congestion (the newest message supersedes the others)."""


def is_droppable(key: str) -> bool:
    """True for a key of a droppable stream (``vgf/<drone>/camera/frame``, ``vgf/<drone>/pose``)."""
    try:
        _, stream = keys.parse_drone_key(key)
    except Exception:
        return False
    return stream in DROPPABLE_STREAMS


def declare_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher on ``key`` with the delivery its stream needs (module docstring)."""
    if is_droppable(key):
        return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA_HIGH
    )


@dataclass
class _Pending:
    put: Callable[[], None]
    next_at: float
    sends: int


class Unconfirmed:
    """State messages put but not yet confirmed by their receiver; re-sent until they are.

    ::

        pending = Unconfirmed(period_s=1.0)
        pending.send("prior", lambda: pub_prior.put(data))   # puts now
        ...
        pending.tick()              # in the client's loop: re-sends what is due
        pending.confirm("prior")    # when the mapper's MapInfo names this prior

    Thread-safe (confirmations arrive on Zenoh callback threads).
    """

    def __init__(self, period_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = float(period_s)
        self.clock = clock
        self._items: dict[str, _Pending] = {}
        self._lock = threading.Lock()
        self.resends = 0
        """Puts made by :meth:`tick` (not counting the first put of each item)."""

    def send(self, name: str, put: Callable[[], None]) -> None:
        """Put now and keep re-sending every ``period_s`` until :meth:`confirm` (replaces ``name``)."""
        put()
        with self._lock:
            self._items[name] = _Pending(put, self.clock() + self.period_s, 1)

    def confirm(self, name: str) -> bool:
        """The receiver has it: stop re-sending. True when it was pending."""
        with self._lock:
            return self._items.pop(name, None) is not None

    def again(self, name: str) -> None:
        """Make ``name`` due now (a receiver (re)appeared and needs it again)."""
        with self._lock:
            item = self._items.get(name)
            if item is not None:
                item.next_at = self.clock()

    def tick(self) -> int:
        """Re-send every pending item that is due; returns how many were put."""
        now = self.clock()
        with self._lock:
            due = [(n, it) for n, it in self._items.items() if it.next_at <= now]
            for _, it in due:
                it.next_at = now + self.period_s
                it.sends += 1
        for _, it in due:
            it.put()
        self.resends += len(due)
        return len(due)

    def pending(self) -> list[str]:
        with self._lock:
            return sorted(self._items)

    def sends(self, name: str) -> int:
        """How often ``name`` has been put so far (0 when not pending)."""
        with self._lock:
            item = self._items.get(name)
            return item.sends if item is not None else 0
