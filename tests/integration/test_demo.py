"""``make demo`` (``python -m pipeline.demo``) runs the closed loop end to end and writes its picture."""

from __future__ import annotations

import json

import pytest

from pipeline import demo

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_demo_flies_and_writes_the_picture(tmp_path, stand_in_model, capsys):
    model = demo.DEFAULT_MODEL if demo.DEFAULT_MODEL.is_file() else stand_in_model
    rc = demo.main(["--out", str(tmp_path), "--model", str(model)])
    out = capsys.readouterr().out
    assert "result:" in out and "map error near the track" in out
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["outcome"] in ("success", "collision", "timeout", "no_path")
    # the loop ran and the refined map came back; the exit code is 0 only if the drone reached the goal
    assert summary["map_queried"], summary["map_error"]
    assert rc == demo.exit_code(summary["outcome"]) == summary["exit_code"]
    assert summary["counters"]["frames"] > 10 and summary["counters"]["paths"] >= 1
    assert (tmp_path / "demo.png").stat().st_size > 50_000
    if model == stand_in_model:  # the stand-in keeps the prior: the map error cannot improve
        assert summary["map_l1_refined_m"] >= summary["map_l1_prior_m"] - 0.5
