"""Size limits applied by the codec. Defaults are conservative for a 1 Gbit/s link and a 224x224 camera."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    """Upper bounds checked on encode and on decode (before any large allocation)."""

    max_message_bytes: int = 8 * 1024 * 1024
    """Largest encoded message, bytes (8 MiB)."""
    max_image_side: int = 4096
    """Largest image width or height, pixels."""
    max_array_elements: int = 4 * 1024 * 1024
    """Largest element count of one array (e.g. a 2048 x 2048 height map)."""
    max_string_len: int = 256
    """Longest string field, characters."""
    max_dict_entries: int = 256
    """Most entries of a counters / metrics map."""

    def __post_init__(self) -> None:
        for name in (
            "max_message_bytes",
            "max_image_side",
            "max_array_elements",
            "max_string_len",
            "max_dict_entries",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"Limits.{name} must be a positive int, got {value!r}")


DEFAULT_LIMITS = Limits()


TRANSPORT_MAX_MESSAGE_BYTES = DEFAULT_LIMITS.max_message_bytes + 64 * 1024
"""Largest message Zenoh itself reassembles and delivers, bytes (8 MiB + 64 KiB = 8454144).

The codec checks ``Limits.max_message_bytes`` only after Zenoh has delivered the whole payload, so
without a transport limit a 200 MB put is first buffered in full by the router and by every
subscriber (Zenoh's own default is 1 GiB). Every Zenoh config of this project therefore sets
``transport/link/rx/max_message_size`` to this value (``services.runtime.config.zenoh_config`` and
``deploy/zenoh/*.json5``): a larger fragmented message is dropped by the receiving transport while
its fragments arrive, and the link stays up. The 64 KiB above the codec limit leave room for Zenoh's
own headers (key expression, encoding, timestamp), so every message the codec accepts passes.

Not covered: a message sent through Zenoh shared memory (same host, sender's SHM pool, 16 MiB by
default) is not reassembled, so this limit does not apply to it; the codec limit still does.
"""
