"""``vgf map``'s sub-commands parse into their typed configs (the integration tests fly them)."""

from __future__ import annotations

import pytest

from common.configcli import parse_config
from services.maptools import GetCommand, GoalCommand, PriorCommand, main_map


def test_goal_takes_the_drone_and_three_numbers_negative_ones_too():
    g = parse_config(GoalCommand, ["d1", "120", "-40", "20", "--goal-id", "3", "--resend-s", "0.5"])
    assert (g.drone, g.x, g.y, g.z, g.goal_id, g.resend_s) == ("d1", 120.0, -40.0, 20.0, 3, 0.5)


def test_prior_and_get_options():
    p = parse_config(PriorCommand, ["d2", "prior.npz", "--prior-id", "7", "--connect", "tcp/10.0.0.2:7447"])
    assert (p.drone, p.file, p.prior_id, p.connect) == ("d2", "prior.npz", 7, "tcp/10.0.0.2:7447")
    assert parse_config(PriorCommand, ["d2", "prior.npz"]).prior_id is None
    g = parse_config(GetCommand, ["d1", "--png", "m.png", "--region", "r0=0;c0=0;h=5;w=5"])
    assert (g.png, g.npz, g.region, g.timeout) == ("m.png", "", "r0=0;c0=0;h=5;w=5", 5.0)


@pytest.mark.parametrize(
    "argv",
    [
        ["goal", "bad id!", "1", "2", "3"],
        ["goal", "d1", "1", "2"],
        ["prior", "d1"],
        ["get", "d1", "--count", "2"],
    ],
)
def test_bad_commands_exit_2_before_any_session(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main_map(argv)
    assert info.value.code == 2 and "error" in capsys.readouterr().err


def test_no_or_unknown_sub_command_prints_the_usage(capsys):
    assert main_map([]) == 2 and main_map(["--help"]) == 0 and main_map(["what"]) == 2
    assert "usage: vgf map {get,watch,prior,goal}" in capsys.readouterr().out
