"""One child process of the launcher: its command, log file, restarts and state."""

from __future__ import annotations

import subprocess
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class LaunchError(RuntimeError):
    """A process did not start or did not come alive in time."""


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen | None = None
    starts: int = 0
    """Times the process was started (the first start, the supervisor's restarts, API restarts)."""
    restarts: int = 0
    """Times the supervisor restarted it after it exited."""
    wanted: bool = False
    """The launcher means it to run: the supervisor restarts it when it exits (off after stop_child)."""
    started_at: float = 0.0
    """``time.monotonic()`` of the last start."""
    restart_times: deque[float] = field(default_factory=deque)
    """``time.monotonic()`` of the supervisor's restarts within ``restart_window_s``."""
    exit_seen: bool = False
    """The supervisor has seen (and reported) the exit of the current process."""
    due: float | None = None
    """``time.monotonic()`` at which the pending restart is due; None: none pending."""
    _log: Any = None

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""
