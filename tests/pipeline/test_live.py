"""``pipeline.live`` and ``python -m pipeline.navigate --live``: episodes flown through the real services."""

from __future__ import annotations

import csv
import json

import pytest

from pipeline import live as L
from pipeline import navigate
from pipeline.runner import OUTCOMES
from services.mapper.fusion import FusionParams
from tests.conftest import ROOT

MODEL = ROOT / "models" / "vgfnet_lite.onnx"


def row(method: str, outcome: str, alt: float = 20.0, seed: int = 0) -> dict:
    return {
        "method": method,
        "style": "sprawl_blocks",
        "city_seed": 9100,
        "altitude": alt,
        "seed": seed,
        "outcome": outcome,
    }


def test_compare_pairs_live_rows_with_the_same_episode_in_process():
    inproc = [row("vgf_rgb", "success"), row("vgf_rgb", "collision", seed=1), row("vgf_rgb", "success", 10.0)]
    live = [
        row("vgf_rgb (live)", "success"),
        row("vgf_rgb (live)", "success", seed=1),
        row("vgf_rgb (live)", "timeout", seed=7),
    ]
    c = L.compare(inproc, live)
    assert len(c["pairs"]) == 2 and len(c["unpaired"]) == 1
    s = c["by_altitude"][20.0]
    assert (s["episodes"], s["inproc_success"], s["live_success"], s["only_live"]) == (2, 1, 2, 1)
    md = L.compare_markdown(inproc, live)
    assert "| 20 m | 2 | 1 | 2 | 1 | 0 | 1 |" in md and "| all |" in md
    assert L.live_name("prior") == "prior+carve (live)"


def test_planner_and_mapper_options_carry_the_in_process_settings(tmp_path):
    cfg = L.LiveConfig(
        costmap={"margin_m": 1.5, "unknown_is_obstacle": True},
        standoff_m=4.0,
        fusion=FusionParams(blend="mean"),
    )
    argv = L.planner_options(cfg, 10.0, indoor=False)
    assert argv[:4] == ["--costmap.mode", "outdoor", "--costmap.flight-altitude", "10"]
    assert "--costmap.standoff-m" in argv and "--costmap.unknown-is-obstacle" in argv
    assert argv[argv.index("--costmap.margin-m") + 1] == "1.5"
    model = tmp_path / "m.onnx"
    assert L.mapper_options(cfg, model) == ["--model", str(model), "--fusion.blend", "mean"]
    fusion = FusionParams(carve=False, carve_sigma=2.5)
    assert L.mapper_options(L.LiveConfig(fusion=fusion), model) == [
        "--model",
        str(model),
        "--no-fusion.carve",
        "--fusion.carve-sigma",
        "2.5",
    ]
    with pytest.raises(ValueError, match="does not fly live"):
        L.LiveConfig(method="true_map")


def test_navigate_live_refuses_methods_that_do_not_fly_live(tmp_path):
    argv = ["--live", "--methods", "true_map", "--quick", "--out", str(tmp_path), "--log-level", "ERROR"]
    with pytest.raises(SystemExit) as e:
        navigate.main(argv)
    assert e.value.code == 2


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.skipif(not MODEL.is_file(), reason="the shipped model is not there")
def test_one_short_episode_live_and_in_process(tmp_path, capsys):
    """One ~80 m episode in a small city: in-process with SLAM keypoints, then live through the router,
    SLAM, mapper (shipped RGB model) and planner processes with the simulated drone at 10 Hz."""
    out = tmp_path / "live"
    rc = navigate.main(
        [
            "--styles",
            "sprawl_blocks",
            "--altitudes",
            "20",
            "--episodes",
            "1",
            "--cities",
            "1",
            "--city-seed-base",
            "9101",
            "--size-m",
            "256",
            "--dist-m",
            "60",
            "80",
            "--methods",
            "vgf_rgb",
            "--keypoints",
            "slam",
            "--live",
            "--with-inprocess",
            "--out",
            str(out),
            "--json",
            str(out / "t3.json"),
            "--log-level",
            "WARNING",
        ]
    )
    assert rc == 0
    with open(out / "episodes.csv") as f:
        eps = list(csv.DictReader(f))
    live = [r for r in eps if r["method"] == "vgf_rgb (live)"]
    inproc = [r for r in eps if r["method"] == "vgf_rgb"]
    assert len(live) == 1 and len(inproc) == 1
    lr, ir = live[0], inproc[0]
    logs = out / "live" / "logs"
    assert lr["outcome"] in OUTCOMES, (lr, {p.name: p.read_text()[-2000:] for p in logs.glob("*.log")})
    assert int(lr["frames"]) > 0 and lr["keypoints"] == L.KEYPOINTS
    assert ir["outcome"] in OUTCOMES and int(ir["frames"]) > 0
    key = ("style", "city_seed", "altitude", "seed", "shortest_m")
    assert [lr[k] for k in key] == [ir[k] for k in key]  # the same episode
    first = json.loads((out / "episodes.live.jsonl").read_text().splitlines()[0])
    assert first["method"] == "vgf_rgb (live)" and first["drone"] == "e0"
    doc = json.loads((out / "t3.json").read_text())
    assert doc["config"]["methods"] == ["vgf_rgb", "vgf_rgb (live)"]
    assert doc["config"]["live"]["flown"] == {"vgf_rgb (live)": 1}
    md = (out / "table3.md").read_text()
    assert "| vgf_rgb (live) | slam service |" in md and "| 20 m | 1 |" in md
    for name in ("router", "mapper", "planner", "slam"):
        assert (logs / f"{name}.log").is_file()
    assert L.main(["compare", str(out / "episodes.csv"), str(out / "episodes.csv")]) == 0
    assert "| all | 1 |" in capsys.readouterr().out
