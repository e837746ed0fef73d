"""The bus interface shared by the real Zenoh :class:`~services.runtime.service.Service` and the in-memory
:class:`~services.runtime.testing.FakeBus`, and the delivery logic both use.

A service's ``node`` wires its pure ``core`` to a ``Bus``; unit tests pass a ``FakeBus``, the process
passes a ``Service``. Handler contract:

* subscription handler: ``handler(msg)`` (or ``handler(msg, key)`` with ``with_key=True``). It may return
  ``None`` or an iterable of ``(key, message)`` pairs, which are published.
* queryable handler: ``handler(key, params)`` where ``key`` is the query's key expression and ``params``
  its selector parameters (``dict[str, str]``). It returns ``None`` (no reply), one message (replied on the
  query's key when that is concrete, else on the declared key), or an iterable of ``(key, message)``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from proto import Message, ProtoError, Status, decode, encode
from services.runtime.drones import check_message_drone
from services.runtime.log import RateLimitedLog
from services.runtime.metrics import Counters, LatencyWindow

Outputs = Iterable[tuple[str, Message]] | None
Handler = Callable[..., Outputs]
QueryHandler = Callable[[str, dict[str, str]], Any]

DEFAULT_FIFO = 256
"""Default depth of a FIFO subscription; further samples are dropped (and counted) while it is full."""


@dataclass
class SubSpec:
    """One subscription as the delivery logic sees it."""

    key: str
    msg_type: type[Message] | None
    handler: Handler
    latest_only: bool
    queue: int
    with_key: bool
    per_key: bool = False
    """One buffer per concrete key (drone), drained round robin."""
    dynamic: bool = False
    """``key`` is not subscribed itself: only the keys added with :meth:`BaseBus.add_key` (each within it)."""
    filtered: bool = True
    """Subject to the bus's :attr:`BaseBus.key_filter` (off for a stream that discovers drones)."""


def _has_wildcard(key: str) -> bool:
    return "*" in key or "$" in key


def _params(text: str) -> dict[str, str]:
    """Selector parameters ``a=1;b=2`` as a dict (a bare name maps to ``""``)."""
    out: dict[str, str] = {}
    for part in text.split(";"):
        if part:
            name, _, value = part.partition("=")
            out[name] = value
    return out


class BaseBus:
    """Counters, status and the decode -> handle -> publish path common to every bus."""

    def __init__(self, service: str, instance: str, drone_id: str | None = None) -> None:
        self.service = service
        self.instance = instance
        self.drone_id = drone_id
        self.counters = Counters()
        self.latency = LatencyWindow()
        self.log = logging.LoggerAdapter(
            logging.getLogger(f"vgf.{service}"), {"vgf_service": service, "vgf_drone": drone_id or "-"}
        )
        self._ratelog = RateLimitedLog(self.log)
        self._metrics: dict[str, float] = {}
        self._metrics_lock = threading.Lock()
        self._state = "ok"
        self._t0 = time.monotonic()
        self.key_filter: Callable[[str], bool] | None = None
        """``key -> bool``: samples of subscriptions whose key it refuses are dropped on arrival, before
        they are copied or decoded (counted ``not_owned``): a sharded service's drones of other owners."""
        self._drones_source: Callable[[], dict[str, int]] | None = None

    # ----------------------------------------------------------- interface (implemented by subclasses)
    def subscribe(
        self,
        key: str,
        msg_type: type[Message] | None,
        handler: Handler,
        *,
        latest_only: bool = False,
        queue: int | None = None,
        with_key: bool = False,
        per_key: bool | None = None,
        dynamic: bool = False,
        filtered: bool = True,
    ) -> Any:
        """Run ``handler`` for every valid message on ``key`` (a key expression, wildcards allowed).

        ``msg_type=None`` hands the raw payload bytes to the handler; ``msg_type=Message`` accepts any
        type. ``latest_only`` keeps only the newest ``queue`` (default 1) samples, dropping older ones
        (counted as ``dropped`` and ``superseded``); otherwise a FIFO of ``queue`` (default 256)
        samples, dropping new ones while full (counted as ``dropped`` and logged). ``per_key``
        (default: when ``key`` has a wildcard) gives every concrete key (drone) its own queue.
        ``dynamic``: subscribe nothing yet; :meth:`add_key` adds concrete keys within ``key`` (a fleet
        instance subscribes to its own drones' frames only). ``filtered=False``: the bus's
        :attr:`key_filter` does not apply (the stream a fleet instance learns drone ids from).
        """
        raise NotImplementedError

    def add_key(self, sub: Any, key: str) -> None:
        """Also deliver the samples on ``key`` to ``sub`` (what :meth:`subscribe` returned)."""
        raise NotImplementedError

    def remove_key(self, sub: Any, key: str) -> None:
        """Stop delivering ``key`` (added with :meth:`add_key`) to ``sub``."""
        raise NotImplementedError

    def _put(self, key: str, data: bytes) -> None:
        raise NotImplementedError

    def declare_queryable(self, key: str, handler: QueryHandler) -> Any:
        """Answer queries on ``key`` with ``handler(key, params)`` (see module docstring)."""
        raise NotImplementedError

    def query(self, selector: str, msg_type: type[Message] | None = None, timeout: float = 2.0) -> list[Any]:
        """Ask the queryables matching ``selector`` and decode their replies (``msg_type``: as)."""
        raise NotImplementedError

    def watch_instances(self, service: str, on_change: Callable[[frozenset[str]], Any]) -> Any:
        """Call ``on_change(instances)`` with the live instances of ``service`` (their liveliness tokens
        ``vgf/alive/<service>/<instance>``, this one's included when it is of that service), now and at
        every change, from a thread of the bus (never a Zenoh thread)."""
        raise NotImplementedError

    # ----------------------------------------------------------------------------- common API
    def publish(self, key: str, msg: Message) -> None:
        """Encode ``msg`` and put it on the concrete ``key``. Raises ``ProtoError`` if it cannot encode."""
        self.publish_raw(key, encode(msg))

    def publish_raw(self, key: str, data: bytes) -> None:
        """Put already encoded bytes on ``key``."""
        self._put(key, data)
        self.counters.inc("published")

    def count(self, name: str, n: int = 1) -> None:
        """Bump a service-specific counter; it shows in the Status ``counters``."""
        self.counters.inc(name, n)

    def set_metric(self, name: str, value: float) -> None:
        """Set a gauge shown in the Status ``metrics`` (finite float)."""
        with self._metrics_lock:
            self._metrics[name] = float(value)

    def set_drones_source(self, fn: Callable[[], dict[str, int]] | None) -> None:
        """``fn() -> {drone: version}``: the drones this instance serves, shown in Status ``drones``
        (the first 256 by id) and counted in the ``drones_owned`` metric."""
        self._drones_source = fn

    def accepts(self, key: str) -> bool:
        """Whether :attr:`key_filter` lets a sample on ``key`` through (counts ``not_owned`` when not)."""
        f = self.key_filter
        if f is None or f(key):
            return True
        self.counters.inc("not_owned")
        return False

    def set_state(self, state: str) -> None:
        """``"ok"``, ``"degraded"`` or ``"error"``; shown in Status."""
        self._state = state

    def status(self) -> Status:
        """The Status message this instance answers on ``vgf/status/<service>/<instance>``."""
        p50, p95 = self.latency.percentiles_ms(50, 95)
        drones = None
        if self._drones_source is not None:
            served = self._drones_source()
            self.set_metric("drones_owned", float(len(served)))
            drones = {d: int(max(0, served[d])) for d in sorted(served)[:256]}
        with self._metrics_lock:
            metrics = {k: v for k, v in self._metrics.items() if v == v and abs(v) != float("inf")}
        return Status(
            service=self.service,
            instance=self.instance,
            drone_id=self.drone_id,
            state=self._state,
            uptime_s=time.monotonic() - self._t0,
            counters=self.counters.snapshot(),
            latency_p50_ms=p50,
            latency_p95_ms=p95,
            metrics=metrics,
            drones=drones,
        )

    # -------------------------------------------------------------------------- delivery logic
    def _deliver(self, sub: SubSpec, key: str, payload: bytes) -> None:
        """Decode, check, run the handler and publish what it returns. Never raises."""
        if sub.msg_type is None:
            msg: Any = payload
        else:
            try:
                msg = decode(payload, None if sub.msg_type is Message else sub.msg_type)
                check_message_drone(key, msg)
            except ProtoError as e:
                self.counters.inc("decode_errors")
                self._ratelog.warning(f"decode:{sub.key}", "dropped bad message on %s: %s", key, e)
                return
        t = time.perf_counter()
        try:
            out = sub.handler(msg, key) if sub.with_key else sub.handler(msg)
            if out is not None:
                for out_key, out_msg in out:
                    self.publish(out_key, out_msg)
        except Exception as e:
            self.counters.inc("handler_errors")
            self.log.error("handler for %s failed on %s: %r", sub.key, key, e, exc_info=True)
        finally:
            self.latency.add(time.perf_counter() - t)

    def _answer(
        self, declared: str, handler: QueryHandler, key: str, params: dict[str, str]
    ) -> list[tuple[str, bytes]]:
        """Run a query handler and return the encoded replies (raises what the handler raises)."""
        out = handler(key, params)
        if out is None:
            return []
        if isinstance(out, Message):
            reply_key = key if not _has_wildcard(key) else declared
            if _has_wildcard(reply_key):
                raise ValueError(
                    f"queryable {declared!r} got wildcard query {key!r}: return (key, msg) pairs"
                )
            return [(reply_key, encode(out))]
        return [(k, encode(m)) for k, m in out]
