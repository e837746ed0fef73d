"""Every benchmark script starts as the README runs it (``python bench/<name>.py``): ``--help`` works
from the script's own folder, so no script shadows a package (``bench/pipeline.py`` once hid
``pipeline``) and every import resolves."""

from __future__ import annotations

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
