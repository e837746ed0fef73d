"""The rmw_zenoh conventions (ROS 2 Jazzy / Rolling, ``rmw_zenoh_cpp``) as pure string and byte work.

What a ROS 2 node on rmw_zenoh expects from a peer, from ``ros2/rmw_zenoh``
(``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``, ``attachment_helpers.cpp``, ``qos.cpp``,
``rmw_publisher_data.cpp``):

* **data keys** ``<domain_id>/<topic without leading slash>/<DDS type name>/<RIHS01 type hash>``, e.g.
  ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...1a18`` (:func:`topic_key`). A subscriber
  matches publishers of the same name, type and hash only.
* **payloads** CDR with the little-endian encapsulation header ``00 01 00 00``
  (:mod:`common.ros2.types`).
* **attachment** on every sample (:func:`attachment`): zenoh-ext serialization of the sequence number
  (int64 LE, from 1), the source timestamp (int64 LE, ns since the Unix epoch) and the 16-byte
  publisher gid (as a sequence: a LEB128 length byte ``0x10`` then the bytes): 33 bytes.
* **liveliness tokens** for graph discovery (``ros2 node list``, ``ros2 topic list``, matching):
  ``@ros2_lv/<domain>/<session zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node name>``
  and, for publishers (``MP``), subscriptions (``MS``), services (``SS``) and clients (``SC``),
  ``/<topic>/<DDS type name>/<type hash>/<qos>`` after it (:func:`node_token`, :func:`entity_token`).
  Every ``/`` inside a name is written ``%`` (the root namespace and enclave ``/`` become ``%``). A
  node's own token has ``<node id>/<node id>/NN``. The QoS part is ``<reliability>:<durability>:
  <history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>`` (one chunk)
  with every component left empty where it equals rmw_zenoh's default (reliable, volatile, keep last,
  depth 42, infinite durations, automatic liveliness) (:func:`qos_to_keyexpr`).

Nothing here imports Zenoh; the node (``services/ros2``) declares what these functions name.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass

from common.ros2.types import dds_type_name, type_hash, typename_from_dds

ADMIN_SPACE = "@ros2_lv"
"""Prefix of every rmw_zenoh liveliness token."""
SLASH_REPLACEMENT = "%"
"""How rmw_zenoh writes ``/`` inside one key chunk (``mangle_name``)."""
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")
"""Node, message publisher, message subscription, service server, service client."""
GID_SIZE = 16
"""``RMW_GID_STORAGE_SIZE`` since ROS 2 Iron (Jazzy: 16 bytes)."""
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE
"""Bytes of an rmw_zenoh sample attachment."""
MAX_DOMAIN_ID = 232
"""Largest ROS 2 domain id (REP/``ROS_DOMAIN_ID``: 0-101 portable, up to 232 on Linux)."""

# rmw enum values (rmw/types.h)
RELIABILITY = {"reliable": 1, "best_effort": 2}
DURABILITY = {"transient_local": 1, "volatile": 2}
HISTORY = {"keep_last": 1, "keep_all": 2}
DEFAULT_DEPTH = 42
"""rmw_zenoh's default history depth (``qos.cpp``); a depth equal to it is left empty in tokens."""

_NAME_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_FQ_NAME_RE = re.compile(rf"/(?:{_NAME_TOKEN}(?:/{_NAME_TOKEN})*)?")
_NODE_NAME_RE = re.compile(_NAME_TOKEN)


def validate_topic(name: str) -> str:
    """A fully qualified ROS 2 topic name (``/a/b``) from ``name``; a relative name is taken relative to
    the root namespace (``a/b`` -> ``/a/b``). ``ValueError`` for anything ROS 2 would refuse: empty
    tokens, a token starting with a digit, characters other than ``A-Z a-z 0-9 _``, a trailing ``/``,
    ``__`` (reserved), ``~`` or substitutions."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"topic name must be a non-empty string, got {name!r}")
    fq = name if name.startswith("/") else "/" + name
    if fq == "/" or not _FQ_NAME_RE.fullmatch(fq) or "__" in fq:
        raise ValueError(
            f"{name!r} is not a valid ROS 2 topic name (tokens of A-Z a-z 0-9 _, no digit first)"
        )
    return fq


def validate_namespace(ns: str) -> str:
    """A fully qualified node namespace: ``/`` (the root) or ``/a/b``."""
    if ns in ("", "/"):
        return "/"
    return validate_topic(ns)


def validate_node_name(name: str) -> str:
    """A ROS 2 node name: one token of ``A-Z a-z 0-9 _``, not starting with a digit."""
    if not isinstance(name, str) or not _NODE_NAME_RE.fullmatch(name) or "__" in name:
        raise ValueError(f"{name!r} is not a valid ROS 2 node name")
    return name


def validate_domain(domain_id: int) -> int:
    if not isinstance(domain_id, int) or isinstance(domain_id, bool) or not 0 <= domain_id <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS domain id must be an int in 0..{MAX_DOMAIN_ID}, got {domain_id!r}")
    return domain_id


def mangle(name: str) -> str:
    """rmw_zenoh's ``mangle_name``: every ``/`` becomes ``%`` (so a name is one key chunk)."""
    return name.replace("/", SLASH_REPLACEMENT)


def demangle(chunk: str) -> str:
    """Inverse of :func:`mangle`."""
    return chunk.replace(SLASH_REPLACEMENT, "/")


def topic_key(domain_id: int, topic: str, typename: str, hash_: str | None = None) -> str:
    """The Zenoh key of a ROS 2 topic: ``<domain>/<topic without leading />/<DDS type>/<hash>``.

    ``hash_`` defaults to the RIHS01 hash of ``typename``; pass ``"*"`` for a subscription that takes
    any hash of the type (e.g. from another distro)."""
    fq = validate_topic(topic)
    h = type_hash(typename) if hash_ is None else hash_
    return f"{validate_domain(domain_id)}/{fq[1:]}/{dds_type_name(typename)}/{h}"


@dataclass(frozen=True)
class TopicKey:
    """A parsed data key (:func:`parse_topic_key`)."""

    domain_id: int
    topic: str
    """Fully qualified, with the leading ``/``."""
    typename: str
    """``pkg/msg/Type``."""
    type_hash: str


def parse_topic_key(key: str) -> TopicKey:
    """Split a data key of :func:`topic_key`; ``ValueError`` if it is not one."""
    parts = str(key).split("/")
    if len(parts) < 4:
        raise ValueError(f"{key!r} is not a ROS 2 data key <domain>/<topic>/<type>/<hash>")
    try:
        domain = int(parts[0])
    except ValueError:
        raise ValueError(f"{key!r}: domain {parts[0]!r} is not a number") from None
    topic = validate_topic("/" + "/".join(parts[1:-2]))
    return TopicKey(validate_domain(domain), topic, typename_from_dds(parts[-2]), parts[-1])


@dataclass(frozen=True)
class Qos:
    """The QoS of a topic endpoint as rmw_zenoh advertises it. Deadline, lifespan and liveliness are
    always the defaults (infinite, automatic): the bridge sets no others."""

    reliability: str = "reliable"
    """``"reliable"`` or ``"best_effort"``."""
    durability: str = "volatile"
    """``"volatile"`` or ``"transient_local"``."""
    history: str = "keep_last"
    """``"keep_last"`` or ``"keep_all"``."""
    depth: int = 10
    """History depth (keep last); rclcpp's default is 10."""

    def __post_init__(self) -> None:
        for name, table in (("reliability", RELIABILITY), ("durability", DURABILITY), ("history", HISTORY)):
            if getattr(self, name) not in table:
                raise ValueError(f"Qos.{name}: {getattr(self, name)!r} is not one of {sorted(table)}")
        if not isinstance(self.depth, int) or self.depth < 0:
            raise ValueError(f"Qos.depth must be an int >= 0, got {self.depth!r}")


def qos_to_keyexpr(qos: Qos) -> str:
    """The QoS chunk of a token (``qos_to_keyexpr`` of rmw_zenoh): default components left empty, so
    reliable, volatile, keep last 10 is ``::,10:,:,:,,``."""
    rel = "" if qos.reliability == "reliable" else str(RELIABILITY[qos.reliability])
    dur = "" if qos.durability == "volatile" else str(DURABILITY[qos.durability])
    hist = "" if qos.history == "keep_last" else str(HISTORY[qos.history])
    depth = "" if qos.depth == DEFAULT_DEPTH else str(qos.depth)
    return f"{rel}:{dur}:{hist},{depth}:,:,:,,"


def qos_from_keyexpr(chunk: str) -> Qos:
    """Parse a QoS chunk (reliability, durability, history and depth; the rest must be defaults)."""
    parts = chunk.split(":")
    if len(parts) != 6:
        raise ValueError(f"{chunk!r} is not an rmw_zenoh QoS chunk (6 ':'-separated parts)")
    hist = parts[2].split(",")
    if len(hist) != 2:
        raise ValueError(f"{chunk!r}: history part {parts[2]!r} is not <kind>,<depth>")

    def pick(table: dict[str, int], value: str, default: str) -> str:
        if not value:
            return default
        for name, num in table.items():
            if str(num) == value:
                return name
        raise ValueError(f"{chunk!r}: unknown QoS value {value!r}")

    return Qos(
        reliability=pick(RELIABILITY, parts[0], "reliable"),
        durability=pick(DURABILITY, parts[1], "volatile"),
        history=pick(HISTORY, hist[0], "keep_last"),
        depth=int(hist[1]) if hist[1] else DEFAULT_DEPTH,
    )


def node_token(
    domain_id: int, zid: str, node_id: int, node_name: str, namespace: str = "/", enclave: str = "/"
) -> str:
    """The liveliness token of a node: ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<name>``."""
    return "/".join(
        [
            ADMIN_SPACE,
            str(validate_domain(domain_id)),
            _zid(zid),
            str(int(node_id)),
            str(int(node_id)),
            "NN",
            mangle(enclave),
            mangle(validate_namespace(namespace)),
            mangle(validate_node_name(node_name)),
        ]
    )


def entity_token(
    kind: str,
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    node_name: str,
    topic: str,
    typename: str,
    qos: Qos,
    namespace: str = "/",
    enclave: str = "/",
    hash_: str | None = None,
) -> str:
    """The liveliness token of a publisher (``kind="MP"``) or subscription (``"MS"``) of a node."""
    if kind not in ("MP", "MS", "SS", "SC"):
        raise ValueError(f"entity kind must be MP, MS, SS or SC, got {kind!r}")
    return "/".join(
        [
            ADMIN_SPACE,
            str(validate_domain(domain_id)),
            _zid(zid),
            str(int(node_id)),
            str(int(entity_id)),
            kind,
            mangle(enclave),
            mangle(validate_namespace(namespace)),
            mangle(validate_node_name(node_name)),
            mangle(validate_topic(topic)),
            mangle(dds_type_name(typename)),
            mangle(type_hash(typename) if hash_ is None else hash_),
            qos_to_keyexpr(qos),
        ]
    )


@dataclass(frozen=True)
class Token:
    """A parsed liveliness token (:func:`parse_token`)."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node_name: str
    topic: str | None = None
    typename: str | None = None
    type_hash: str | None = None
    qos: Qos | None = None


def parse_token(token: str) -> Token:
    """Split an rmw_zenoh liveliness token (as ``Entity::make(keyexpr)`` does); ``ValueError`` if bad."""
    parts = str(token).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or any(not p for p in parts):
        raise ValueError(f"{token!r} is not an rmw_zenoh liveliness token")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise ValueError(f"{token!r}: unknown entity kind {kind!r}")
    base = dict(
        domain_id=validate_domain(int(parts[1])),
        zid=parts[2],
        node_id=parts[3],
        entity_id=parts[4],
        kind=kind,
        enclave=demangle(parts[6]),
        namespace=demangle(parts[7]),
        node_name=demangle(parts[8]),
    )
    if kind == "NN":
        if len(parts) != 9:
            raise ValueError(f"{token!r}: a node token has 9 chunks, got {len(parts)}")
        return Token(**base)  # type: ignore[arg-type]
    if len(parts) != 13:
        raise ValueError(f"{token!r}: an entity token has 13 chunks, got {len(parts)}")
    return Token(
        **base,  # type: ignore[arg-type]
        topic=demangle(parts[9]),
        typename=typename_from_dds(demangle(parts[10])),
        type_hash=demangle(parts[11]),
        qos=qos_from_keyexpr(parts[12]),
    )


def _zid(zid: str) -> str:
    z = str(zid)
    if not z or not all(c in "0123456789abcdef" for c in z):
        raise ValueError(f"zenoh id must be lower-case hex, got {zid!r}")
    return z


def entity_gid(token: str) -> bytes:
    """A 16-byte publisher gid derived from its liveliness token.

    rmw_zenoh takes the XXH3-128 of the token; this takes the first 16 bytes of its SHA-256 (stdlib
    only). Receivers use the gid as an opaque publisher id (``rmw_message_info_t.publisher_gid``), so
    any value unique per publisher will do."""
    return hashlib.sha256(token.encode()).digest()[:GID_SIZE]


def attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment rmw_zenoh puts on (and expects with) every sample:
    int64 LE sequence number, int64 LE source timestamp (ns since the Unix epoch), then the gid as a
    zenoh-ext sequence (LEB128 length ``0x10``, 16 bytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"gid must be {GID_SIZE} bytes, got {len(gid)}")
    return struct.pack("<qqB", int(sequence_number), int(source_timestamp_ns), GID_SIZE) + bytes(gid)


@dataclass(frozen=True)
class Attachment:
    """A parsed sample attachment."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def parse_attachment(data: bytes) -> Attachment:
    """Inverse of :func:`attachment`; ``ValueError`` if ``data`` is not one."""
    raw = bytes(data)
    if len(raw) != ATTACHMENT_SIZE or raw[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment ({len(raw)} bytes, want {ATTACHMENT_SIZE})")
    seq, ts, _ = struct.unpack_from("<qqB", raw)
    return Attachment(seq, ts, raw[17:])


__all__ = [
    "ADMIN_SPACE",
    "ATTACHMENT_SIZE",
    "DEFAULT_DEPTH",
    "GID_SIZE",
    "Attachment",
    "Qos",
    "TopicKey",
    "Token",
    "attachment",
    "demangle",
    "entity_gid",
    "entity_token",
    "mangle",
    "node_token",
    "parse_attachment",
    "parse_token",
    "parse_topic_key",
    "qos_from_keyexpr",
    "qos_to_keyexpr",
    "topic_key",
    "validate_domain",
    "validate_namespace",
    "validate_node_name",
    "validate_topic",
]
