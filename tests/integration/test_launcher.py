"""``vgf up`` as a user runs it: starts the router and services, shows their status, stops on SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from services.launcher import LauncherConfig, router_argv, service_argv
from tests.conftest import ROOT, get_free_port

pytestmark = pytest.mark.integration


def test_print_commands_are_the_launchers_argv():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.launcher",
            "--endpoint",
            "tcp/127.0.0.1:7999",
            "--drone",
            "d7",
            "--print-commands",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    lines = [json.loads(x) for x in out.stdout.strip().splitlines()]
    cfg = LauncherConfig(endpoint="tcp/127.0.0.1:7999", drone="d7")
    assert lines == [router_argv(cfg)] + [service_argv(cfg, s) for s in ("slam", "mapper", "planner")]
    assert lines[1][-2:] == ["--runtime.drone-id", "d7"]


def test_vgf_up_starts_reports_and_stops_cleanly(tmp_path):
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    logs = tmp_path / "logs"
    proc = _vgf_up(endpoint, logs, services=("slam", "planner"))
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.rstrip())
            if line.startswith("vgf up:"):
                break
        assert any(x.startswith("vgf up: 2 services alive") for x in lines), "\n".join(lines)
        table = [x for x in lines if x.startswith(("router ", "slam ", "planner "))]
        assert len(table) == 3 and all("running" in x for x in table), table
        assert all(" yes " in x for x in table if not x.startswith("router")), table  # liveliness tokens
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
        stopped_in = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0
    assert "stopped: slam=0, planner=0, router=0" in rest, rest
    assert stopped_in < 15
    for name in ("router", "slam", "planner"):
        text = (logs / f"{name}.log").read_text()
        assert f"start: vgf {name}" in text


def _vgf_up(endpoint: str, logs, *extra: str, services: tuple[str, ...] = ("planner",)) -> subprocess.Popen:
    """``vgf up`` as a process on ``endpoint`` with ``services``, logs in ``logs``."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.launcher",
            "--endpoint",
            endpoint,
            "--services",
            *services,
            "--log-dir",
            str(logs),
            "--stop-timeout-s",
            "5",
            "--restart-backoff-s",
            "0.2",
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _read_until(proc: subprocess.Popen, lines: list[str], needle: str, timeout: float = 60.0) -> bool:
    """Read ``proc``'s output into ``lines`` until a line contains ``needle`` (False at EOF / timeout)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            return False
        lines.append(line.rstrip())
        if needle in line:
            return True
    return False


def _router_pid(lines: list[str]) -> int:
    return int(next(x for x in lines if x.startswith("router ")).split()[1])


def test_vgf_up_restarts_a_killed_router_and_keeps_running(tmp_path):
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    proc = _vgf_up(endpoint, tmp_path / "logs")
    lines: list[str] = []
    try:
        assert _read_until(proc, lines, "vgf up: 1 services alive"), "\n".join(lines)
        assert "restart on" in lines[-1]
        os.kill(_router_pid(lines), signal.SIGKILL)
        assert _read_until(proc, lines, "all 1 services alive again"), "\n".join(lines)
        assert any("router back on " + endpoint in x for x in lines), "\n".join(lines)
        assert proc.poll() is None  # still supervising
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, rest
    assert "stopped: planner=0, router=0" in rest, rest
    table = [x for x in (lines + rest.splitlines()) if x.startswith("router ")]
    assert table[-1].split()[2:5] == ["running", "-", "1"], table  # one restart, counted


def test_vgf_up_no_restart_stops_when_the_router_dies(tmp_path):
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    proc = _vgf_up(endpoint, tmp_path / "logs", "--no-restart")
    lines: list[str] = []
    try:
        assert _read_until(proc, lines, "vgf up: 1 services alive"), "\n".join(lines)
        assert "restart off" in lines[-1]
        os.kill(_router_pid(lines), signal.SIGKILL)
        rest, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 1, rest
    assert "vgf up: gave up: the router exited with -9 and restart is off" in rest, rest
    assert "stopped: planner=0, router=-9" in rest, rest
