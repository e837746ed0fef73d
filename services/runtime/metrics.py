"""Thread-safe counters and a latency window for service status."""

from __future__ import annotations

import threading
from collections import deque

import numpy as np

STANDARD_COUNTERS = ("received", "published", "dropped", "decode_errors", "handler_errors", "queries")


class Counters:
    """Named non-negative integer counters, safe to bump from any thread."""

    def __init__(self, names: tuple[str, ...] = STANDARD_COUNTERS) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, int] = dict.fromkeys(names, 0)

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._values[name] = self._values.get(name, 0) + n

    def get(self, name: str) -> int:
        with self._lock:
            return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


class LatencyWindow:
    """The last ``size`` durations (seconds); percentiles in milliseconds."""

    def __init__(self, size: int = 2048) -> None:
        self._lock = threading.Lock()
        self._values: deque[float] = deque(maxlen=size)

    def add(self, seconds: float) -> None:
        with self._lock:
            self._values.append(seconds)

    def percentiles_ms(self, *qs: float) -> tuple[float, ...]:
        """Percentiles (0-100) in ms; zeros when there are no samples."""
        with self._lock:
            values = np.fromiter(self._values, dtype=np.float64)
        if values.size == 0:
            return tuple(0.0 for _ in qs)
        return tuple(float(v) * 1e3 for v in np.percentile(values, qs))

    def __len__(self) -> int:
        with self._lock:
            return len(self._values)
