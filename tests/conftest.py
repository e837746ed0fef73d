"""Shared fixtures: free localhost ports, a Python Zenoh router subprocess, and managed child processes.

Use in integration tests::

    def test_something(zenoh_router, spawn):
        proc = spawn(["-m", "services.mapper", "--runtime.connect", zenoh_router, ...], ready="ready")
        cfg = client_config(zenoh_router, "test")   # RuntimeConfig for an in-test Service
        ...

Everything listens on 127.0.0.1 only, with multicast scouting off; every process started through
``spawn`` is terminated (SIGTERM, then SIGKILL) at the end of the test.
"""

from __future__ import annotations

import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable


def get_free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(pred: Callable[[], bool], timeout: float = 20.0, poll: float = 0.005) -> bool:
    """Poll ``pred`` until it is true or ``timeout`` seconds pass; returns its last value.

    Generous timeouts on purpose: they bound a hang, they do not measure speed (no timed assertions).
    """
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return bool(pred())
        time.sleep(poll)
    return True


def child_env(**extra: str) -> dict[str, str]:
    """Environment for child processes: unbuffered output, no inherited ZENOH_CONFIG, repo importable."""
    env = dict(os.environ)
    env.pop("ZENOH_CONFIG", None)
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(extra)
    return env


class Proc:
    """A child Python process whose stdout is read line by line; stderr goes to a log file."""

    def __init__(self, args: list[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            [PYTHON, *args],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._log,
            env=env or child_env(),
        )
        self.lines: list[str] = []
        self._buf = b""

    def read_line(self, timeout: float) -> str | None:
        """Next stdout line (without newline), or None at timeout / EOF."""
        assert self.popen.stdout is not None
        deadline = time.monotonic() + timeout
        fd = self.popen.stdout.fileno()
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while b"\n" not in self._buf:
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(left):
                    return None
                chunk = os.read(fd, 65536)
                if not chunk:
                    return None
                self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        text = line.decode(errors="replace")
        self.lines.append(text)
        return text

    def wait_for(self, prefix: str, timeout: float = 20.0) -> str:
        """Read stdout until a line starting with ``prefix``; fail the test (with the log) otherwise."""
        deadline = time.monotonic() + timeout
        while True:
            line = self.read_line(max(0.0, deadline - time.monotonic()))
            if line is None:
                self.fail(f"no line starting with {prefix!r} within {timeout} s")
            if line.startswith(prefix):
                return line

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def fail(self, why: str) -> None:
        rc = self.popen.poll()
        tail = self.log_text()[-4000:]
        pytest.fail(f"{' '.join(self.args)}: {why} (rc={rc})\nstdout: {self.lines}\nstderr:\n{tail}")

    def terminate(self, timeout: float = 5.0) -> int:
        """SIGTERM and wait; SIGKILL after ``timeout``. Returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        return int(self.popen.returncode)

    def stop(self) -> None:
        self.terminate()
        if self.popen.stdout is not None:
            self.popen.stdout.close()
        self._log.close()


@pytest.fixture
def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    return get_free_port()


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., Proc]]:
    """Factory ``spawn(args, ready=None, timeout=20, env=None) -> Proc`` running ``python *args``.

    With ``ready``, waits for a stdout line starting with it. All processes are stopped at teardown.
    """
    procs: list[Proc] = []

    def _spawn(
        args: list[str], ready: str | None = None, timeout: float = 20.0, env: dict | None = None
    ) -> Proc:
        proc = Proc(list(args), tmp_path / f"proc{len(procs)}.log", env)
        procs.append(proc)
        if ready is not None:
            proc.wait_for(ready, timeout)
        return proc

    yield _spawn
    for proc in reversed(procs):
        proc.stop()


def start_router(spawn: Callable[..., Proc], port: int | None = None) -> str:
    """Start ``vgf router`` on a free 127.0.0.1 port; returns its endpoint ``tcp/127.0.0.1:<port>``."""
    endpoint = f"tcp/127.0.0.1:{port or get_free_port()}"
    spawn(
        ["-m", "services.cli", "router", "--listen", endpoint, "--log-level", "WARNING"], ready="router ready"
    )
    return endpoint


@pytest.fixture
def zenoh_router(spawn: Callable[..., Proc]) -> str:
    """A Python Zenoh router subprocess on a free localhost port; the value is its endpoint."""
    return start_router(spawn)


def client_config(endpoint: str, service: str = "test", instance: str = "t0", drone_id: str | None = None):
    """A ``RuntimeConfig`` that joins ``endpoint`` in client mode (nothing else is contacted)."""
    from services.runtime.config import RuntimeConfig

    return RuntimeConfig(
        service=service, instance=instance, drone_id=drone_id, mode="client", connect=[endpoint]
    )
