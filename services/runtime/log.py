"""Logging with the service name and drone id on every line."""

from __future__ import annotations

import logging
import sys
import threading
import time

_FORMAT = "%(asctime)s %(levelname)s %(vgf_service)s[%(vgf_drone)s] %(name)s: %(message)s"


class _Defaults(logging.Filter):
    """Gives records from any logger the two fields the format needs."""

    def __init__(self, service: str, drone: str) -> None:
        super().__init__()
        self.service = service
        self.drone = drone

    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "vgf_service"):
            record.vgf_service = self.service
        if not hasattr(record, "vgf_drone"):
            record.vgf_drone = self.drone
        return True


def setup_logging(service: str, drone_id: str | None = None, level: str | int = "INFO") -> None:
    """Configure the root logger once per process: stderr, one line per record, service and drone id."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_vgf", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler._vgf = True  # type: ignore[attr-defined]
    handler.addFilter(_Defaults(service, drone_id or "-"))
    handler.setFormatter(logging.Formatter(_FORMAT))
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)


class RateLimitedLog:
    """Logs at most one line per ``period_s`` per topic and says how many were suppressed."""

    def __init__(self, logger: logging.Logger | logging.LoggerAdapter, period_s: float = 1.0) -> None:
        self.logger = logger
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, topic: str, msg: str, *args: object) -> None:
        self.log(logging.WARNING, topic, msg, *args)

    def info(self, topic: str, msg: str, *args: object) -> None:
        self.log(logging.INFO, topic, msg, *args)

    def log(self, level: int, topic: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(topic)
            if last is not None and now - last < self.period_s:
                self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
                return
            self._last[topic] = now
            n = self._suppressed.pop(topic, 0)
        if n:
            msg = msg + f" ({n} similar suppressed)"
        self.logger.log(level, msg, *args)
