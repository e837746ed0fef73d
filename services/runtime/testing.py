"""In-memory bus for unit tests of service logic without a Zenoh network.

``FakeBus`` has the same ``subscribe`` / ``publish`` / ``declare_queryable`` / ``count`` / ``status``
interface as :class:`services.runtime.service.Service`, delivers synchronously on the caller's thread,
and passes every message through the real codec, so a test sees exactly what a peer would::

    bus = FakeBus("mapper", drone_id="d1")
    node = MapperNode(bus, core)             # the node subscribes on the bus
    bus.inject(keys.frame_key("d1"), frame)  # -> handlers run now
    assert bus.messages(keys.update_key("d1"), HeightMapTile)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh

from proto import Message, ProtoError, decode, encode
from proto.keys import status_key
from services.runtime.bus import DEFAULT_FIFO, BaseBus, Handler, QueryHandler, SubSpec, _params


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression intersection (``*``, ``**``), pure computation, no session."""
    return bool(zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(key)))


class FakeBus(BaseBus):
    """Synchronous in-memory bus; records everything published in ``published``."""

    def __init__(self, service: str = "test", instance: str = "0", drone_id: str | None = None) -> None:
        super().__init__(service, instance, drone_id)
        self.published: list[tuple[str, Message]] = []
        self.subscriptions: list[SubSpec] = []
        self.queryables: list[tuple[str, QueryHandler]] = []
        self.status_key = status_key(service, instance)
        self.queryables.append((self.status_key, lambda key, params: self.status()))
        self.watchers: list[tuple[str, Callable[[frozenset[str]], Any]]] = []
        self.sub_keys: dict[int, set[str]] = {}
        """The keys added to each dynamic subscription (by ``id`` of its spec)."""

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
    ) -> SubSpec:
        depth = queue if queue is not None else (1 if latest_only else DEFAULT_FIFO)
        spec = SubSpec(key, msg_type, handler, latest_only, depth, with_key, bool(per_key), dynamic, filtered)
        self.subscriptions.append(spec)
        self.sub_keys[id(spec)] = set()
        return spec

    def add_key(self, sub: SubSpec, key: str) -> None:
        self.sub_keys[id(sub)].add(key)

    def remove_key(self, sub: SubSpec, key: str) -> None:
        self.sub_keys[id(sub)].discard(key)

    def declare_queryable(self, key: str, handler: QueryHandler) -> tuple[str, QueryHandler]:
        entry = (key, handler)
        self.queryables.append(entry)
        return entry

    def _put(self, key: str, data: bytes) -> None:
        if "*" in key:
            raise ValueError(f"cannot publish on a wildcard key {key!r}")
        self.published.append((key, decode(data)))
        self._route(key, data)

    def _route(self, key: str, data: bytes, filtered: bool = False) -> None:
        refused: bool | None = None
        for spec in list(self.subscriptions):
            if spec.dynamic:
                hit = any(key_matches(k, key) for k in self.sub_keys[id(spec)])
            else:
                hit = key_matches(spec.key, key)
            if not hit:
                continue
            if filtered and spec.filtered:  # the key filter, once per sample (as on arrival in Zenoh)
                if refused is None:
                    refused = not self.accepts(key)
                if refused:
                    continue
            self._deliver(spec, key, data)

    # ------------------------------------------------------------------------------ test driving
    def inject(self, key: str, msg: Message | bytes) -> None:
        """Deliver a message (or raw bytes, e.g. garbage) as if a remote peer had put it on ``key``."""
        data = msg if isinstance(msg, bytes | bytearray) else encode(msg)
        self.counters.inc("received")
        self._route(key, bytes(data), filtered=True)

    def watch_instances(self, service: str, on_change: Callable[[frozenset[str]], Any]) -> None:
        """Record the watcher and call it with this instance (when of ``service``) alone; tests change
        the live instances with :meth:`set_instances`."""
        self.watchers.append((service, on_change))
        on_change(frozenset({self.instance}) if service == self.service else frozenset())

    def set_instances(self, service: str, instances: set[str] | frozenset[str]) -> None:
        """As if the liveliness tokens of ``service`` were now exactly ``instances``: calls its watchers."""
        for svc, fn in list(self.watchers):
            if svc == service:
                fn(frozenset(instances))

    def query(self, selector: str, msg_type: type[Message] | None = None, timeout: float = 2.0) -> list[Any]:
        """Run matching queryables like ``session.get`` and decode the replies (``timeout`` unused)."""
        key, _, param_str = selector.partition("?")
        params = _params(param_str)
        out: list[Any] = []
        for declared, handler in list(self.queryables):
            if key_matches(declared, key):
                for _, data in self._answer(declared, handler, key, params):
                    out.append(data if msg_type is None else decode(data, msg_type))
        return out

    def messages(self, key: str | None = None, msg_type: type[Message] | None = None) -> list[Any]:
        """Published messages, optionally only those on keys matching ``key`` and of ``msg_type``."""
        return [
            m
            for k, m in self.published
            if (key is None or key_matches(key, k)) and (msg_type is None or isinstance(m, msg_type))
        ]

    def clear(self) -> None:
        self.published.clear()


__all__ = ["FakeBus", "ProtoError", "key_matches"]
