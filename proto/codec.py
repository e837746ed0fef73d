"""msgpack encode / decode of the wire messages.

``encode(msg) -> bytes`` and ``decode(data, expected=None) -> Message``. Every failure raises
:class:`proto.errors.ProtoError`; decoding checks the size limit before parsing and every field after.
"""

from __future__ import annotations

from typing import Any, TypeVar, overload

import msgpack

from proto.errors import ProtoError
from proto.limits import DEFAULT_LIMITS, Limits
from proto.schema import SCHEMA_VERSION, Message, message_types

M = TypeVar("M", bound=Message)

SUPPORTED_VERSIONS = (SCHEMA_VERSION,)


def _reject_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack ext type {code} is not used by this protocol")


def encode(msg: Message, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """Encode a message to msgpack bytes. Raises ``ProtoError`` if it is not a message or too large."""
    if not isinstance(msg, Message):
        raise ProtoError("?", "", f"cannot encode {type(msg).__name__}: not a proto message")
    name = type(msg).__name__
    try:
        data = msgpack.packb(msg.to_wire(), use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:  # a field mutated after construction
        raise ProtoError(name, "", f"cannot pack: {e}") from None
    if len(data) > limits.max_message_bytes:
        raise ProtoError(
            name, "", f"encoded size {len(data)} exceeds the limit {limits.max_message_bytes} bytes"
        )
    return data


@overload
def decode(data: bytes | bytearray | memoryview, expected: None = None, limits: Limits = ...) -> Message: ...


@overload
def decode(data: bytes | bytearray | memoryview, expected: type[M], limits: Limits = ...) -> M: ...


def decode(
    data: bytes | bytearray | memoryview,
    expected: type[Message] | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> Message:
    """Decode and validate one message.

    Args:
        data: the msgpack bytes (e.g. ``sample.payload.to_bytes()``).
        expected: if given, the message must be of this type.
        limits: size limits, checked before allocation.

    Raises:
        ProtoError: for every kind of bad input (never another exception type).
    """
    want = expected.__name__ if expected is not None else "?"
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtoError(want, "", f"expected bytes, got {type(data).__name__}")
    if len(data) > limits.max_message_bytes:
        raise ProtoError(
            want, "", f"message of {len(data)} bytes exceeds the limit {limits.max_message_bytes}"
        )
    if len(data) == 0:
        raise ProtoError(want, "", "empty message")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            ext_hook=_reject_ext,
            max_bin_len=limits.max_message_bytes,
            max_str_len=limits.max_message_bytes,
        )
    except Exception as e:  # msgpack raises ValueError, ExtraData, FormatError, StackError, ...
        raise ProtoError(want, "", f"not valid msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise ProtoError(want, "", f"top level must be a map, got {type(obj).__name__}")
    type_name = obj.get("type")
    if not isinstance(type_name, str):
        raise ProtoError(want, "type", f"missing or not a string: {type_name!r}")
    cls = message_types().get(type_name)
    if cls is None:
        raise ProtoError(want if expected else type_name, "type", f"unknown message type {type_name!r}")
    if expected is not None and cls is not expected:
        raise ProtoError(want, "type", f"expected {want!r}, got {type_name!r}")
    version = obj.get("v")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ProtoError(type_name, "v", f"missing or not an int: {version!r}")
    if version not in SUPPORTED_VERSIONS:
        raise ProtoError(
            type_name, "v", f"unsupported schema version {version} (supported: {SUPPORTED_VERSIONS})"
        )
    try:
        return cls.from_wire(obj, limits)
    except ProtoError:
        raise
    except Exception as e:  # defensive: a validator bug must still surface as the typed error
        raise ProtoError(type_name, "", f"invalid ({type(e).__name__}: {e})") from None
