"""``python -m pipeline.drone``'s config: how the simulated drone joins Zenoh is a nested RuntimeConfig."""

from __future__ import annotations

import pytest

from common.configcli import parse_config
from pipeline.drone import LiveDroneConfig, drone_runtime, main
from services.runtime.config import DEFAULT_ROUTER


def test_default_drone_is_a_client_of_the_local_router():
    cfg = LiveDroneConfig()
    assert cfg.drone == "d1" and cfg.runtime.drone_id == "d1"
    assert (cfg.runtime.service, cfg.runtime.mode, cfg.runtime.connect) == (
        "drone",
        "client",
        [DEFAULT_ROUTER],
    )


def test_runtime_options_are_dotted():
    cfg = parse_config(
        LiveDroneConfig,
        [
            "--runtime.drone-id",
            "e7",
            "--runtime.connect",
            "tcp/127.0.0.1:7500",
            "--altitude",
            "25",
            "--wait-s",
            "5",
        ],
    )
    assert cfg.drone == "e7" and cfg.runtime.connect == ["tcp/127.0.0.1:7500"]
    assert (cfg.altitude, cfg.wait_s, cfg.runtime.mode) == (25.0, 5.0, "client")
    built = LiveDroneConfig(runtime=drone_runtime("e7", "tcp/127.0.0.1:7500"), altitude=25.0, wait_s=5.0)
    assert built.runtime.connect == cfg.runtime.connect and built.drone == cfg.drone


@pytest.mark.parametrize("argv", [["--runtime.drone-id", "bad id"], ["--connect", "tcp/127.0.0.1:7447"]])
def test_bad_drone_options_exit_2(argv):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2


def test_help_lists_the_runtime_options(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--runtime.drone-id" in out and "--runtime.connect" in out and "--altitude" in out
