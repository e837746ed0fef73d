"""``python -m pipeline.demo`` exit codes: 0 reached the goal, 1 did not (or no refined map), 2 setup failed.

No flight and no service process: the mapping itself, and ``main`` with the flight replaced by a stub
(or with the launcher failing to start), on a small city.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import demo
from pipeline.episodes import EpisodeError, make_episode
from services.launcher import Launcher, LaunchError
from sim import city as simcity


@pytest.mark.parametrize(
    ("outcome", "map_ok", "code"),
    [
        ("success", True, 0),
        ("success", False, 1),  # reached the goal, but the refined map could not be queried
        ("collision", True, 1),
        ("collision", False, 1),
        ("timeout", True, 1),
        ("no_path", True, 1),
        ("stopped", True, 1),
        ("error", True, 1),
        ("something_new", True, 1),  # an outcome the demo does not know is not a success
        ("no_services", True, 2),
        ("not_started", True, 2),
        ("not_started", False, 2),
    ],
)
def test_exit_code(outcome, map_ok, code):
    assert demo.exit_code(outcome, map_ok) == code


def test_codes_are_the_documented_ones():
    assert (demo.EXIT_SUCCESS, demo.EXIT_FAILED, demo.EXIT_SETUP) == (0, 1, 2)


def test_verdict_says_why():
    assert "SUCCESS" in demo.verdict("success", "", None)
    v = demo.verdict("collision", "entered cell (3, 4)", None)
    assert "did not reach the goal" in v and "collision" in v and "(3, 4)" in v and "exit 1" in v
    v = demo.verdict("success", "", "no map for 'd1' (no mapper answered)")
    assert "refined map could not be queried" in v and "no mapper answered" in v and "exit 1" in v
    assert "did not reach" not in v
    v = demo.verdict("not_started", "the services did not start: router exited", None)
    assert "setup failed" in v and "exit 2" in v


@pytest.fixture
def small_demo(monkeypatch):
    """``main`` on a 256 m city with a short episode (the default city's episode search is left out)."""
    city = simcity.generate("sprawl_blocks", 9001, size_m=256.0)
    ep = make_episode(city, 5, 20.0, disturb_share=0.3, dist_m=(60.0, 80.0))
    monkeypatch.setattr(demo.simcity, "generate", lambda *a, **k: city)
    monkeypatch.setattr(demo, "pick_episode", lambda *a, **k: (ep, False))
    return ep


def _stub_flight(ep, outcome, refined, map_error):
    def fly_live(args, city, episode, model, out, t0):
        traj = [(ep.start[0] + i, ep.start[1], 0.0) for i in range(5)]
        result = {
            "outcome": outcome,
            "reason": "entered cell (1, 2)" if outcome == "collision" else "",
            "frames": 5,
            "flown_m": 4.0,
            "counters": {"frames": 5, "paths": 2, "tiles": 3},
        }
        return result, traj, [np.array([ep.start, ep.goal])], refined, map_error, "status table"

    return fly_live


@pytest.mark.parametrize(
    ("outcome", "map_ok", "code"),
    [("success", True, 0), ("collision", True, 1), ("success", False, 1), ("timeout", False, 1)],
)
def test_main_exit_code_and_outputs(small_demo, monkeypatch, tmp_path, capsys, outcome, map_ok, code):
    ep = small_demo
    refined = ep.prior.copy() if map_ok else None
    error = None if map_ok else "no map for 'd1' (no mapper answered)"
    monkeypatch.setattr(demo, "fly_live", _stub_flight(ep, outcome, refined, error))
    rc = demo.main(["--out", str(tmp_path), "--model", str(demo.DEFAULT_MODEL)])
    assert rc == code
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["outcome"] == outcome and summary["exit_code"] == code
    assert summary["map_queried"] is map_ok and summary["map_error"] == error
    assert (summary["map_l1_refined_m"] is None) is (not map_ok)
    assert (tmp_path / "demo.png").stat().st_size > 10_000  # the picture is there in every case
    captured = capsys.readouterr()
    last = (captured.out if code == 0 else captured.err).strip().splitlines()[-1]
    assert last.startswith("demo: ") and f"exit {code}" in last
    if not map_ok:
        assert "refined map could not be queried" in last


def test_main_services_not_started_is_2(small_demo, monkeypatch, tmp_path, capsys):
    """The real ``fly_live`` with a launcher that fails to start: exit 2, and still the json and picture."""

    def fail(self):
        raise LaunchError("router exited with 1")

    monkeypatch.setattr(Launcher, "start", fail)
    rc = demo.main(["--out", str(tmp_path), "--model", str(demo.DEFAULT_MODEL)])
    assert rc == 2
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["outcome"] == "not_started" and "router exited with 1" in summary["reason"]
    assert summary["exit_code"] == 2 and summary["counters"] == {}
    assert (tmp_path / "demo.png").is_file()
    assert "the services did not start" in capsys.readouterr().err


def test_main_no_episode_is_2(monkeypatch, tmp_path):
    monkeypatch.setattr(demo.simcity, "generate", lambda *a, **k: None)

    def no_episode(*a, **k):
        raise EpisodeError("no episode found")

    monkeypatch.setattr(demo, "pick_episode", no_episode)
    assert demo.main(["--out", str(tmp_path)]) == 2
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["outcome"] == "not_started" and "no episode found" in summary["reason"]


def test_query_refined_failures(monkeypatch, small_demo):
    ep = small_demo

    def no_map(session, drone, *a, **k):
        raise LookupError("no map for 'd1' (no mapper answered)")

    monkeypatch.setattr(demo, "query_map", no_map)
    assert demo.query_refined(None, ep) == (None, "no map for 'd1' (no mapper answered)")

    class Small:
        heights = np.zeros((4, 4), np.float32)

    monkeypatch.setattr(demo, "query_map", lambda *a, **k: Small())
    refined, why = demo.query_refined(None, ep)
    assert refined is None and "(4, 4)" in why

    class Right:
        heights = ep.prior.copy()

    monkeypatch.setattr(demo, "query_map", lambda *a, **k: Right())
    refined, why = demo.query_refined(None, ep)
    assert why is None and refined.shape == ep.prior.shape


def test_main_flight_crash_is_1(small_demo, monkeypatch, tmp_path, capsys):
    """The real ``fly_live`` with a launcher that 'starts' and a drone whose flight raises: exit 1."""
    ep = small_demo

    class CrashingDrone:
        def __init__(self, cfg, city=None, episode=None):
            self.counters = {"frames": 7, "paths": 1, "tiles": 2}
            self.trajectory = [(ep.start[0], ep.start[1], 0.0)]
            self.paths = []

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def fly(self):
            raise RuntimeError("boom in the flight")

    monkeypatch.setattr(Launcher, "start", lambda self: None)
    monkeypatch.setattr(demo, "LiveDrone", CrashingDrone)
    monkeypatch.setattr(demo, "query_map", lambda *a, **k: type("M", (), {"heights": ep.prior.copy()})())
    rc = demo.main(["--out", str(tmp_path), "--model", str(demo.DEFAULT_MODEL)])
    assert rc == 1
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["outcome"] == "error" and "boom in the flight" in summary["reason"]
    assert summary["counters"]["frames"] == 7 and summary["map_queried"] is True
    assert (tmp_path / "demo.png").is_file()
    assert "RuntimeError: boom in the flight" in capsys.readouterr().err
