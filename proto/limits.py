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
