"""``vgf up`` as a user runs it: starts the router and services, shows their status, stops on SIGTERM."""

from __future__ import annotations

import json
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
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.launcher",
            "--endpoint",
            endpoint,
            "--services",
            "slam",
            "planner",
            "--log-dir",
            str(logs),
            "--stop-timeout-s",
            "5",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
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
