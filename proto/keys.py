"""Zenoh key expressions of every stream, and validation of the ids inside them.

Per-drone streams live under ``vgf/<drone>/...``; per-service ones under ``vgf/status/...`` and
``vgf/alive/...``. Ids are 1-64 characters of ``A-Z a-z 0-9 _ . -`` starting with a letter or digit, so
they can never contain the key-expression specials ``/ * $ ? #``. ``status`` and ``alive`` are reserved
and cannot be drone ids (they would collide with the service keys).
"""

from __future__ import annotations

import re

from proto.errors import ProtoError

ROOT = "vgf"

ID_PUNCTUATION = "_.-"
"""The characters beside ASCII letters and digits an id may hold (never first)."""
ID_MAX_LEN = 64
ID_RE = re.compile(rf"[A-Za-z0-9][A-Za-z0-9{re.escape(ID_PUNCTUATION)}]{{0,{ID_MAX_LEN - 1}}}")
"""The one id rule (drone, service and instance ids); :func:`validate_drone_id` adds the reserved names."""
RESERVED_DRONE_IDS = frozenset({"status", "alive"})

# stream name -> key suffix after vgf/<drone>/
STREAMS: dict[str, str] = {
    "frame": "camera/frame",
    "keypoints": "slam/keypoints",
    "prior": "map/prior",
    "update": "map/update",
    "height": "map/height",
    "info": "map/info",
    "goal": "plan/goal",
    "path": "plan/path",
    "pose": "pose",
}

STATUS_ALL = f"{ROOT}/status/**"
"""Selector that reaches every status queryable."""
ALIVE_ALL = f"{ROOT}/alive/**"
"""Key expression of every liveliness token."""


def _is_id_char(ch: str) -> bool:
    return ch.isascii() and (ch.isalnum() or ch in ID_PUNCTUATION)


def id_from(text: str, fallback: str = "id", max_len: int = 40) -> str:
    """``text`` reduced to a valid id: other characters become ``-``, punctuation is stripped from both
    ends, at most ``max_len`` characters (``fallback`` when nothing is left), e.g. a host name."""
    out = "".join(ch if _is_id_char(ch) else "-" for ch in text).strip(ID_PUNCTUATION)[:max_len]
    return out.strip(ID_PUNCTUATION) or fallback


def _validate_id(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise ProtoError("Key", what, f"expected str, got {type(value).__name__}")
    if not value:
        raise ProtoError("Key", what, "must not be empty")
    if not ID_RE.fullmatch(value):
        bad = sorted({ch for ch in value if not _is_id_char(ch)})
        detail = f" (bad characters: {''.join(bad)!r})" if bad else ""
        raise ProtoError(
            "Key", what, f"{value!r} is not a valid id: 1-64 of A-Z a-z 0-9 _ . -, alphanumeric first{detail}"
        )
    return value


def validate_drone_id(drone_id: object) -> str:
    """Return ``drone_id`` if it is a valid drone id, else raise ``ProtoError("Key", "drone_id", ...)``."""
    _validate_id(drone_id, "drone_id")
    assert isinstance(drone_id, str)
    if drone_id in RESERVED_DRONE_IDS:
        raise ProtoError("Key", "drone_id", f"{drone_id!r} is reserved")
    return drone_id


def validate_name(name: object, what: str = "service") -> str:
    """Validate a service or instance name (same character rules as drone ids)."""
    return _validate_id(name, what)


def drone_key(drone_id: str, stream: str) -> str:
    """``vgf/<drone>/<suffix>`` for a stream name of :data:`STREAMS`."""
    try:
        suffix = STREAMS[stream]
    except KeyError:
        raise ProtoError("Key", "stream", f"unknown stream {stream!r}; known: {sorted(STREAMS)}") from None
    return f"{ROOT}/{validate_drone_id(drone_id)}/{suffix}"


def any_drone(stream: str) -> str:
    """Key expression matching one stream of every drone, e.g. ``vgf/*/camera/frame``."""
    try:
        return f"{ROOT}/*/{STREAMS[stream]}"
    except KeyError:
        raise ProtoError("Key", "stream", f"unknown stream {stream!r}; known: {sorted(STREAMS)}") from None


def parse_drone_key(key: str) -> tuple[str, str]:
    """Split ``vgf/<drone>/<suffix>`` into ``(drone_id, stream)``; ``ProtoError`` if it is not one."""
    parts = str(key).split("/", 2)
    if len(parts) != 3 or parts[0] != ROOT:
        raise ProtoError("Key", "key", f"{key!r} is not a vgf/<drone>/... key")
    drone = validate_drone_id(parts[1])
    for stream, suffix in STREAMS.items():
        if parts[2] == suffix:
            return drone, stream
    raise ProtoError("Key", "key", f"{key!r}: unknown stream suffix {parts[2]!r}")


def frame_key(drone_id: str) -> str:
    return drone_key(drone_id, "frame")


def keypoints_key(drone_id: str) -> str:
    return drone_key(drone_id, "keypoints")


def prior_key(drone_id: str) -> str:
    return drone_key(drone_id, "prior")


def update_key(drone_id: str) -> str:
    return drone_key(drone_id, "update")


def height_key(drone_id: str) -> str:
    return drone_key(drone_id, "height")


def info_key(drone_id: str) -> str:
    return drone_key(drone_id, "info")


def goal_key(drone_id: str) -> str:
    return drone_key(drone_id, "goal")


def path_key(drone_id: str) -> str:
    return drone_key(drone_id, "path")


def pose_key(drone_id: str) -> str:
    return drone_key(drone_id, "pose")


def status_key(service: str, instance: str) -> str:
    """``vgf/status/<service>/<instance>`` (queryable answering a Status message)."""
    return f"{ROOT}/status/{validate_name(service, 'service')}/{validate_name(instance, 'instance')}"


def alive_key(service: str, instance: str) -> str:
    """``vgf/alive/<service>/<instance>`` (liveliness token)."""
    return f"{ROOT}/alive/{validate_name(service, 'service')}/{validate_name(instance, 'instance')}"
