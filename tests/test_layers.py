"""The layer contracts of ``pyproject.toml`` (``[tool.importlinter]``): kept by the code as it is, and
broken by an import that points up, so ``make test`` fails on a wrong arrow."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

PACKAGES = ("proto", "common", "services", "sim", "pipeline", "tests")
LINT = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(not LINT.exists(), reason="import-linter is not installed (the dev extra)")


def lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(LINT), "--config", str(root / "pyproject.toml"), "--no-cache"],
        cwd=root, capture_output=True, text=True, env={"PYTHONPATH": str(root), "PATH": ""},
    )  # fmt: skip


def copy_tree(dst: Path) -> Path:
    for name in PACKAGES:
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def test_the_code_keeps_every_contract():
    out = lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


@pytest.mark.parametrize(
    "module, bad_import, contract",
    [
        ("sim/render.py", "import services.runtime.delivery", "the simulated world imports no service"),
        ("services/mapper/fusion.py", "from sim import city", "the services never import the simulator"),
        ("services/slam/core.py", "import services.planner.grid", "the three services are independent"),
        ("proto/codec.py", "import common.window", "layers"),
        ("services/planner/core.py", "import pipeline.episodes", "layers"),
    ],
)
def test_an_import_that_points_up_breaks_a_contract(tmp_path, module, bad_import, contract):
    root = copy_tree(tmp_path)
    f = root / module
    f.write_text(f.read_text() + f"\n\ndef _wrong_arrow():\n    {bad_import}  # noqa\n")
    out = lint(root)
    assert out.returncode != 0, out.stdout
    broken = [line for line in out.stdout.splitlines() if line.rstrip().endswith("BROKEN")]
    assert any(contract in line for line in broken), out.stdout
