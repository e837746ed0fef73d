"""The Zenoh service runtime: one ``Service`` per process, shared by SLAM, mapper and planner.

::

    cfg = RuntimeConfig(service="mapper", drone_id="d1")
    with Service(cfg) as svc:
        svc.subscribe(keys.frame_key("d1"), Frame, on_frame, latest_only=True)
        svc.declare_queryable(keys.height_key("d1"), lambda key, params: current_map)
        svc.run()          # blocks until SIGINT / SIGTERM (or svc.stop()), then closes within 2 s

Handlers run on one worker thread per subscription, never on a Zenoh thread. Every instance declares a
status queryable ``vgf/status/<service>/<instance>`` (answers a ``Status``) and a liveliness token
``vgf/alive/<service>/<instance>``.
"""

from __future__ import annotations

import signal
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from types import FrameType
from typing import Any

import zenoh

from proto import Message, ProtoError, decode
from proto.keys import alive_key, status_key
from services.runtime.bus import (
    DEFAULT_FIFO,
    BaseBus,
    Handler,
    QueryHandler,
    SubSpec,
    _has_wildcard,
    _params,
)
from services.runtime.config import RuntimeConfig, open_session
from services.runtime.delivery import declare_publisher
from services.runtime.log import setup_logging

MAX_KEYS_PER_SUBSCRIPTION = 1024
"""Most concrete keys (drones) one wildcard subscription buffers at once; beyond, samples are dropped."""
WATCH_SEED_TIMEOUT_S = 1.0
"""Longest :meth:`Service.watch_instances` waits for the liveliness query of the instances alive now."""
JOIN_BUDGET_S = 1.0
"""Total time ``close`` waits for worker threads; they are daemons, so a stuck handler cannot block exit."""


class Subscription:
    """A Zenoh subscriber feeding bounded buffers drained by one worker thread.

    With ``per_key`` (the default for wildcard keys such as ``vgf/*/map/prior``) every concrete key has
    its own buffer of ``queue`` samples, drained round robin: one drone's burst cannot push another
    drone's messages out (a single latest-only slot shared by all drones lost 1 prior of 3 in a burst).
    """

    def __init__(self, bus: Service, spec: SubSpec) -> None:
        self.spec = spec
        self._bus = bus
        self._bufs: OrderedDict[str, deque[tuple[str, bytes]]] = OrderedDict()
        self._n = 0
        self._cond = threading.Condition()
        self._closed = False
        self.received = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._loop, name=f"vgf-sub:{spec.key}", daemon=True)
        self._thread.start()
        self._zsubs: dict[str, Any] = {}
        """Zenoh subscribers by key: the spec's own key, or (``dynamic``) the keys added."""
        if not spec.dynamic:
            self._zsubs[spec.key] = bus.session.declare_subscriber(spec.key, self._on_sample)

    def add_key(self, key: str) -> None:
        """Subscribe to ``key`` too (a ``dynamic`` subscription's keys; idempotent)."""
        with self._cond:
            if self._closed or key in self._zsubs:
                return
        zsub = self._bus.session.declare_subscriber(key, self._on_sample)
        with self._cond:
            if self._closed or key in self._zsubs:
                keep = False
            else:
                self._zsubs[key] = zsub
                keep = True
        if not keep:
            zsub.undeclare()

    def remove_key(self, key: str) -> None:
        """Stop subscribing to ``key`` (idempotent)."""
        with self._cond:
            zsub = self._zsubs.pop(key, None)
        if zsub is not None:
            try:
                zsub.undeclare()
            except Exception:  # session already closed
                pass

    @property
    def keys(self) -> list[str]:
        """The keys subscribed now."""
        with self._cond:
            return list(self._zsubs)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # Zenoh callback thread: keep it short
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        self._bus.counters.inc("received")
        if self.spec.filtered and not self._bus.accepts(key):  # another owner's drone: no copy, no decode
            return
        payload = sample.payload.to_bytes()
        slot = key if self.spec.per_key else ""
        with self._cond:
            if self._closed:
                return
            self.received += 1
            buf = self._bufs.get(slot)
            if buf is None:
                if len(self._bufs) >= MAX_KEYS_PER_SUBSCRIPTION:
                    self.dropped += 1
                    self._bus.counters.inc("dropped_too_many_keys")
                    self._bus._ratelog.warning(
                        f"keys:{self.spec.key}",
                        "dropped a sample on %s: more than %d keys pending on %s",
                        key,
                        MAX_KEYS_PER_SUBSCRIPTION,
                        self.spec.key,
                    )
                    return
                buf = self._bufs[slot] = deque()
            if len(buf) >= self.spec.queue:
                self.dropped += 1
                self._bus.counters.inc("dropped")
                if not self.spec.latest_only:
                    self._bus._ratelog.warning(
                        f"full:{slot}",
                        "queue of %s full (%d): dropped a sample on %s",
                        self.spec.key,
                        self.spec.queue,
                        key,
                    )
                    return  # FIFO full: drop the newest, never block Zenoh
                self._bus.counters.inc("superseded")
                buf.popleft()  # latest-only: drop the oldest
                self._n -= 1
            buf.append((key, payload))
            self._n += 1
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._n and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                slot, buf = next(iter(self._bufs.items()))
                key, payload = buf.popleft()
                self._n -= 1
                del self._bufs[slot]
                if buf:
                    self._bufs[slot] = buf  # round robin: this key goes to the back
            self._bus._deliver(self.spec, key, payload)

    def pending(self) -> int:
        with self._cond:
            return self._n

    def close(self) -> None:
        with self._cond:
            zsubs, self._zsubs = list(self._zsubs.values()), {}
        for zsub in zsubs:
            try:
                zsub.undeclare()
            except Exception:  # session already closed
                pass
        with self._cond:
            self._closed = True
            self._bufs.clear()
            self._n = 0
            self._cond.notify_all()

    def join(self, timeout: float) -> None:
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)


class Service(BaseBus):
    """A service instance on Zenoh. See the module docstring; API documented in docs/CONTRACTS.md."""

    def __init__(
        self,
        cfg: RuntimeConfig,
        session: zenoh.Session | None = None,
        *,
        configure_logging: bool = False,
        handle_signals: bool = False,
    ) -> None:
        """``handle_signals``: install the SIGINT / SIGTERM handlers of :meth:`run` now, before the
        liveliness token is declared (main thread only), so that a signal sent as soon as the service
        shows alive stops it cleanly even before :meth:`run` (restored at :meth:`close`)."""
        super().__init__(cfg.service, cfg.instance, cfg.drone_id)
        if configure_logging:
            setup_logging(cfg.service, cfg.drone_id, cfg.log_level)
        self.cfg = cfg
        self._own_session = session is None
        self.session: zenoh.Session = session if session is not None else open_session(cfg)
        self._lock = threading.Lock()
        self._closed = False
        self._stop = threading.Event()
        self._subs: list[Subscription] = []
        self._queryables: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._threads: list[threading.Thread] = []
        self.status_key = status_key(cfg.service, cfg.instance)
        self.alive_key = alive_key(cfg.service, cfg.instance)
        self._previous_signals: dict[signal.Signals, Any] = {}
        if handle_signals:
            self._install_signals()
        try:
            self._queryables.append(
                self.session.declare_queryable(
                    self.status_key, self._query_callback(self.status_key, lambda k, p: self.status(), False)
                )
            )
            self._token = self.session.liveliness().declare_token(self.alive_key)
        except Exception:
            self.close()
            raise
        self.log.info("started %s/%s (zenoh id %s)", cfg.service, cfg.instance, self.session.zid())

    # ------------------------------------------------------------------------------ subscriptions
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
    ) -> Subscription:
        depth = queue if queue is not None else (1 if latest_only else DEFAULT_FIFO)
        if depth < 1:
            raise ValueError(f"queue must be >= 1, got {depth}")
        self._ensure_open()
        per = _has_wildcard(key) if per_key is None else per_key
        spec = SubSpec(key, msg_type, handler, latest_only, depth, with_key, per, dynamic, filtered)
        sub = Subscription(self, spec)
        with self._lock:
            self._subs.append(sub)
        return sub

    def add_key(self, sub: Subscription, key: str) -> None:
        sub.add_key(key)

    def remove_key(self, sub: Subscription, key: str) -> None:
        sub.remove_key(key)

    # ------------------------------------------------------------------------------ publishing
    def _put(self, key: str, data: bytes) -> None:
        if self._closed:  # a handler that finished while the service closes: nothing to publish on
            self.counters.inc("unpublished_at_close")
            return
        try:
            self._publisher(key).put(data)
        except (zenoh.ZError, RuntimeError):
            if not self._closed:
                raise
            self.counters.inc("unpublished_at_close")  # close() ran in between and undeclared it

    def _publisher(self, key: str) -> zenoh.Publisher:
        """The publisher of ``key``: BLOCK congestion control for state, DROP for frames and poses
        (:mod:`services.runtime.delivery`)."""
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                self._ensure_open()
                pub = declare_publisher(self.session, key)
                self._publishers[key] = pub
            return pub

    def wait_matching(self, key: str, timeout: float = 5.0) -> bool:
        """Wait until some subscriber matches ``key`` (samples put before that are lost). True if matched."""
        pub = self._publisher(key)
        deadline = time.monotonic() + timeout
        # The stubs say bool; zenoh 1.10 returns a MatchingStatus object (always truthy) with `.matching`.
        while not getattr(pub.matching_status, "matching", False):
            if time.monotonic() >= deadline or self._stop.is_set():
                return False
            time.sleep(0.01)
        return True

    # ------------------------------------------------------------------------------ queries
    def declare_queryable(self, key: str, handler: QueryHandler) -> Any:
        self._ensure_open()
        q = self.session.declare_queryable(key, self._query_callback(key, handler, True))
        with self._lock:
            self._queryables.append(q)
        return q

    def _query_callback(
        self, declared: str, handler: QueryHandler, counted: bool
    ) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            try:
                if counted:
                    self.counters.inc("queries")
                key = str(query.key_expr)
                params = _params(str(query.parameters))
                t = time.perf_counter()
                try:
                    replies = self._answer(declared, handler, key, params)
                except LookupError as e:  # nothing to answer for that key (yet): an answer, not a fault
                    self.counters.inc("queries_not_found")
                    self._ratelog.info(f"notfound:{declared}", "query on %s: %s", key, e)
                    query.reply_err(f"{type(e).__name__}: {e}".encode())
                    return
                except Exception as e:
                    self.counters.inc("handler_errors")
                    self.log.error("queryable %s failed on %s: %r", declared, key, e, exc_info=True)
                    query.reply_err(f"{type(e).__name__}: {e}".encode())
                    return
                finally:
                    if counted:
                        self.latency.add(time.perf_counter() - t)
                for reply_key, data in replies:
                    query.reply(reply_key, data)
            except Exception as e:  # never let an exception escape into Zenoh
                self.log.warning("query on %s could not be answered: %r", declared, e)
            finally:
                query.drop()

        return on_query

    def query(self, selector: str, msg_type: type[Message] | None = None, timeout: float = 2.0) -> list[Any]:
        """``session.get`` and decode the replies (bad replies are counted as decode errors and skipped)."""
        self._ensure_open()
        out, errors = get_messages(self.session, selector, msg_type, timeout)
        if errors:
            n_err = sum(e.startswith(ERROR_REPLY) for e in errors)
            if n_err:
                self.counters.inc("error_replies", n_err)
            if len(errors) > n_err:
                self.counters.inc("decode_errors", len(errors) - n_err)
            for err in errors:
                log = self._ratelog.info if err.startswith(ERROR_REPLY) else self._ratelog.warning
                log(f"reply:{selector}", "bad reply to %s: %s", selector, err)
        return out

    # ------------------------------------------------------------------------------ liveliness
    def watch_instances(self, service: str, on_change: Callable[[frozenset[str]], Any]) -> threading.Thread:
        """See :meth:`BaseBus.watch_instances`: a liveliness subscriber on ``vgf/alive/<service>/*``
        feeding one thread that calls ``on_change``; the first call, with the instances a liveliness
        query finds alive now, is made here, before this returns."""
        self._ensure_open()
        prefix = alive_key(service, "x")[:-1]
        members: set[str] = {self.instance} if service == self.service else set()
        lock = threading.Lock()
        changed = threading.Event()
        changed.set()

        def on_token(sample: zenoh.Sample) -> None:  # Zenoh thread: keep it short
            key = str(sample.key_expr)
            if not key.startswith(prefix):
                return
            name = key[len(prefix) :]
            with lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    members.add(name)
                elif name != self.instance or service != self.service:
                    members.discard(name)
            changed.set()

        sub = self.session.liveliness().declare_subscriber(f"{prefix}*", on_token, history=True)
        with self._lock:
            self._queryables.append(sub)
        # the tokens alive now, before returning: a node's first view is settled before it subscribes
        for reply in self.session.liveliness().get(f"{prefix}*", timeout=WATCH_SEED_TIMEOUT_S):
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                if key.startswith(prefix):
                    with lock:
                        members.add(key[len(prefix) :])
        changed.clear()  # before the snapshot: a token that comes after it wakes the thread
        with lock:
            first = frozenset(members)
        on_change(first)

        def loop() -> None:
            last: frozenset[str] | None = first
            while not self._stop.is_set():
                if not changed.wait(0.2):
                    continue
                changed.clear()
                with lock:
                    now = frozenset(members)
                if now == last:
                    continue
                last = now
                try:
                    on_change(now)
                except Exception as e:
                    self.counters.inc("handler_errors")
                    self.log.error("instances of %s: handler failed: %r", service, e, exc_info=True)

        th = threading.Thread(target=loop, name=f"vgf-instances:{service}", daemon=True)
        with self._lock:
            self._threads.append(th)
        th.start()
        return th

    # ------------------------------------------------------------------------------ periodic work
    def every(self, period_s: float, fn: Callable[[], Any], name: str = "periodic") -> threading.Thread:
        """Call ``fn()`` every ``period_s`` seconds on its own thread until the service stops."""
        if period_s <= 0:
            raise ValueError("period_s must be > 0")

        def loop() -> None:
            while not self._stop.wait(period_s):
                t = time.perf_counter()
                try:
                    fn()
                except Exception as e:
                    self.counters.inc("handler_errors")
                    self.log.error("%s failed: %r", name, e, exc_info=True)
                finally:
                    self.latency.add(time.perf_counter() - t)

        th = threading.Thread(target=loop, name=f"vgf-every:{name}", daemon=True)
        with self._lock:
            self._threads.append(th)
        th.start()
        return th

    # ------------------------------------------------------------------------------ lifecycle
    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from any thread or a signal handler)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`stop` (True) or ``timeout`` (False)."""
        return self._stop.wait(timeout)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.log.info("signal %d: shutting down", signum)
        self._stop.set()

    def _install_signals(self) -> None:
        if self._previous_signals or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous_signals[sig] = signal.signal(sig, self._on_signal)

    def _restore_signals(self) -> None:
        previous, self._previous_signals = self._previous_signals, {}
        if threading.current_thread() is threading.main_thread():
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def run(self, install_signals: bool = True) -> None:
        """Block until SIGINT / SIGTERM or :meth:`stop`, then :meth:`close`."""
        if install_signals:
            self._install_signals()
        try:
            while not self._stop.wait(0.2):
                pass
        finally:
            self.close()

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent). Returns within about 1 s."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs, queryables = list(self._subs), list(self._queryables)
            pubs, threads = list(self._publishers.values()), list(self._threads)
        self._stop.set()
        for sub in subs:
            sub.close()
        deadline = time.monotonic() + JOIN_BUDGET_S
        for sub in subs:  # a handler in flight finishes (its outputs are counted, not put) before they go
            sub.join(max(0.0, deadline - time.monotonic()))
        for entity in [*queryables, *pubs, getattr(self, "_token", None)]:
            if entity is None:
                continue
            try:
                entity.undeclare()
            except Exception:
                pass
        if self._own_session:
            try:
                self.session.close()
            except Exception as e:
                self.log.warning("closing the zenoh session failed: %r", e)
        for th in threads:
            if th is not threading.current_thread():
                th.join(max(0.0, deadline - time.monotonic()))
        self._restore_signals()
        self.log.info("closed")

    def _ensure_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"service {self.service}/{self.instance} is closed")

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


ERROR_REPLY = "error reply: "
"""How :func:`get_messages` words a queryable's error reply (a ``LookupError`` there is "not found")."""


def get_messages(
    session: zenoh.Session, selector: str, msg_type: type[Message] | None = None, timeout: float = 2.0
) -> tuple[list[Any], list[str]]:
    """``session.get(selector)``: decoded replies and the reasons of bad or error replies."""
    out: list[Any] = []
    errors: list[str] = []
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is None:
            err = reply.err
            errors.append(f"{ERROR_REPLY}{err.payload.to_bytes().decode(errors='replace') if err else '?'}")
            continue
        data = reply.ok.payload.to_bytes()
        if msg_type is None:
            out.append(data)
            continue
        try:
            out.append(decode(data, msg_type))
        except ProtoError as e:
            errors.append(str(e))
    return out, errors
