"""The `vgf` command: dispatch, help, and the router's clean shutdown."""

from __future__ import annotations

import time

import pytest

from services import cli
from tests.conftest import get_free_port, wait_until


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


# Every verb's --help, in-process (a "95%" in a docstring once crashed `vgf slam --help`: argparse
# %-formats help texts).
VGF_HELP = [
    ["slam"],
    ["slam", "run"],
    ["slam", "annotate"],
    ["mapper"],
    ["planner"],
    ["up"],
    ["router"],
    ["status"],
    ["echo"],
    ["map", "get"],
    ["map", "watch"],
]


@pytest.mark.parametrize("verb", VGF_HELP, ids=" ".join)
def test_every_vgf_verb_has_a_help(verb, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main([*verb, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "usage:" in out and "--help" in out


@pytest.mark.parametrize("verb", [[], ["city"], ["preview"], ["dataset"]], ids=lambda v: " ".join(v) or "-")
def test_every_vgf_sim_subcommand_has_a_help(verb, capsys):
    from pipeline import cli as sim_cli

    if verb:
        with pytest.raises(SystemExit) as info:  # argparse's --help of the sub-command's config
            sim_cli.main([*verb, "--help"])
        assert info.value.code == 0
    else:
        assert sim_cli.main(["--help"]) == 0 and sim_cli.main([]) == 2
    assert "usage: vgf-sim" in capsys.readouterr().out


@pytest.mark.parametrize("module", ["pipeline.train", "pipeline.export", "pipeline.evaluate"])
def test_the_model_tools_have_a_help(module, capsys):
    pytest.importorskip("torch")
    import importlib

    with pytest.raises(SystemExit) as info:
        importlib.import_module(module).main(["--help"])
    assert info.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_a_percent_sign_in_a_field_doc_or_default_is_shown_as_it_is():
    from dataclasses import dataclass

    from common.configcli import build_parser, parse_config

    @dataclass
    class WithPercent:
        share: float = 0.95
        """Quantile (95%, 2 dof)."""
        label: str = "50%"
        """A default with a percent sign."""

    text = build_parser(WithPercent, prog="p").format_help()
    assert "(95%, 2 dof)" in text and "'50%'" in text
    assert parse_config(WithPercent, ["--label", "10%"]).label == "10%"


@pytest.mark.integration
def test_router_logs_the_endpoints_of_its_config_file(spawn, tmp_path):
    port = get_free_port()
    conf = tmp_path / "router.json5"
    conf.write_text(
        '{mode: "router", scouting: {multicast: {enabled: false}}, '
        f'listen: {{endpoints: ["tcp/127.0.0.1:{port}"]}}}}'
    )
    proc = spawn(["-m", "services.cli", "router", "--zenoh-config", str(conf)], ready="router ready")
    assert wait_until(lambda: "listening on" in proc.log_text(), timeout=5)
    text = proc.log_text()
    assert f"listening on tcp/127.0.0.1:{port} (config {conf})" in text, text
    assert ":7447" not in text, text  # not the default endpoint
    assert proc.terminate() == 0
