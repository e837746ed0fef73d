"""Every benchmark script starts as the README runs it (``python bench/<name>.py``): ``--help`` works
from the script's own folder, so no script shadows a package (``bench/pipeline.py`` once hid
``pipeline``) and every import resolves."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import ROOT

SCRIPTS = sorted(p.name for p in (ROOT / "bench").glob("*.py"))


def test_there_are_benchmarks_and_none_is_named_after_a_package():
    packages = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    assert len(SCRIPTS) >= 6
    assert not {s.removesuffix(".py") for s in SCRIPTS} & packages


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_benchmark_answers_help(script):
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / script), "--help"], cwd=ROOT / "bench", capture_output=True,
        text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage" in out.stdout


@pytest.mark.slow
@pytest.mark.integration
def test_the_fleet_bench_accounts_for_every_frame(tmp_path):
    """The smallest fleet (2 drones at 2 Hz, 3 s, one mapper, a router): tiles come back and every frame
    put is a tile, superseded or dropped with a reason the mapper counts."""
    out = tmp_path / "fleet.json"
    argv = ["--drones", "2", "--instances", "1", "--seconds", "3", "--warmup-s", "1", "--no-saturation"]
    argv += ["--frames-per-drone", "4", "--log-dir", str(tmp_path), "--json", str(out)]
    run = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "fleet.py"), *argv], cwd=ROOT / "bench", capture_output=True,
        text=True, timeout=240,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    res = json.loads(out.read_text())
    (row,) = res["rows"]
    assert row["tiles"] > 0 and not row["failure"]
    assert row["put"] == row["tiles"] + row["superseded"] + row["dropped"] + row["unaccounted"]
    assert row["unaccounted"] == 0 and res["unaccounted_frames"] == 0
    assert row["frame_to_tile_p95_ms"] is not None and row["frame_to_tile_p95_ms"] > 0
