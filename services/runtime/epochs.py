"""Drone epochs: one rule, for every service, for what a frame's ``seq`` (and ``session``) means.

A drone numbers its frames (and poses) with ``seq``, increasing. Receivers see restarts, gaps, repeats
and nonsense; each service used to have its own rule (SLAM dropped every frame after one seq of
1,000,000 forever; the mapper had another restart rule). :class:`EpochTracker` is the one rule:

* the first message of a drone opens epoch 1;
* a ``session`` different from the one seen (a drone that restarted and says so) opens a new epoch;
* ``seq`` above the last: accepted; a jump of more than ``max_gap`` opens a new epoch (a bogus seq,
  or a drone that was away long enough that nothing carried over is still valid);
* ``seq`` equal to or below the last: dropped as stale, unless it is ``restart_gap`` or more below it
  (or at most ``restart_floor``): the drone restarted its numbering, and a new epoch opens.

A service resets its per-drone stream state (SLAM tracking, the mapper's pairing cache) when a new
epoch opens. One bogus seq of 1,000,000 costs two epochs (the jump there and the restart back), never
the drone. The verdicts are counted by the caller; see ``proto/README.md`` section "Epochs".
"""

from __future__ import annotations

from dataclasses import dataclass

ACCEPT = "accept"
"""The message continues the drone's epoch."""
STALE = "stale"
"""At or below the last seq of the epoch, and not a restart: drop it."""
NEW_EPOCH = "new_epoch"
"""A new epoch begins with this message: reset stream state, then use it."""


@dataclass(frozen=True)
class EpochRule:
    """The thresholds of the rule (the same defaults in every service)."""

    max_gap: int = 1000
    """A seq more than this above the last opens a new epoch (100 s of frames at 10 Hz)."""
    restart_gap: int = 64
    """A seq this much (or more) below the last is a restarted drone: a new epoch."""
    restart_floor: int = 1
    """A seq at or below this, below the last, is a restarted drone (drones count from 0 or 1)."""

    def __post_init__(self) -> None:
        for name in ("max_gap", "restart_gap"):
            if getattr(self, name) < 1:
                raise ValueError(f"EpochRule.{name} must be >= 1, got {getattr(self, name)}")
        if self.restart_floor < 0:
            raise ValueError(f"EpochRule.restart_floor must be >= 0, got {self.restart_floor}")


@dataclass(frozen=True)
class Verdict:
    """What :meth:`EpochTracker.observe` says of one message."""

    action: str
    """:data:`ACCEPT`, :data:`STALE` or :data:`NEW_EPOCH`."""
    epoch: int
    """The drone's epoch after this message (1, 2, ...)."""
    reason: str = ""
    """Why a new epoch opened or the message is stale (for the log)."""
    gap: int = 0
    """Frames skipped before an accepted message (``seq - last - 1``; 0 for the next one)."""


class EpochTracker:
    """Per-drone epoch state of one stream (not thread-safe: the caller serialises per stream)."""

    def __init__(self, rule: EpochRule | None = None) -> None:
        self.rule = rule or EpochRule()
        self._last: dict[str, tuple[int | None, int, int]] = {}
        """drone -> (session, last seq, epoch)."""

    def epoch(self, drone: str) -> int:
        """The drone's current epoch (0 before its first message)."""
        got = self._last.get(drone)
        return got[2] if got is not None else 0

    def last_seq(self, drone: str) -> int | None:
        got = self._last.get(drone)
        return got[1] if got is not None else None

    def forget(self, drone: str) -> None:
        self._last.pop(drone, None)

    def observe(self, drone: str, seq: int, session: int | None = None) -> Verdict:
        """Classify the message ``seq`` (with the drone's ``session`` when it sends one) and record it."""
        r = self.rule
        prev = self._last.get(drone)
        if prev is None:
            self._last[drone] = (session, seq, 1)
            return Verdict(NEW_EPOCH, 1, "first message")
        p_session, last, epoch = prev
        reason = ""
        if session is not None and p_session is not None and session != p_session:
            reason = f"new session {session} (was {p_session})"
        elif seq > last + r.max_gap:
            reason = f"seq jumped from {last} to {seq} (> {r.max_gap})"
        elif seq <= last:
            if last - seq >= r.restart_gap or (seq < last and seq <= r.restart_floor):
                reason = f"seq restarted at {seq} after {last}"
            else:
                return Verdict(STALE, epoch, f"seq {seq} after {last}")
        if reason:
            self._last[drone] = (session, seq, epoch + 1)
            return Verdict(NEW_EPOCH, epoch + 1, reason)
        self._last[drone] = (session if session is not None else p_session, seq, epoch)
        return Verdict(ACCEPT, epoch, gap=seq - last - 1)
