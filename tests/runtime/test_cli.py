"""The `vgf` command: dispatch, help, and the router's clean shutdown."""

from __future__ import annotations

import time

import pytest

from services import cli
from tests.conftest import get_free_port


def test_help_and_unknown_command(capsys):
    assert cli.main(["--help"]) == 0
    assert "router" in capsys.readouterr().out
    assert cli.main(["no-such-command"]) == 2
    assert cli.main([]) == 2


def test_service_subcommand_dispatches_to_its_main(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["echo", "--help"])
    assert info.value.code == 0
    assert "--runtime.connect" in capsys.readouterr().out


@pytest.mark.integration
def test_router_runs_and_stops_on_sigterm_within_2_s(spawn):
    endpoint = f"tcp/127.0.0.1:{get_free_port()}"
    proc = spawn(["-m", "services.cli", "router", "--listen", endpoint], ready="router ready")
    t0 = time.monotonic()
    rc = proc.terminate(timeout=10.0)
    assert rc == 0 and time.monotonic() - t0 < 2.0
