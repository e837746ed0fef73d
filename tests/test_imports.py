"""Imports sit at the top of a module (issue 15): an import inside a function hides an arrow from the
layer contracts and a cost from the reader. The exception is a deliberately deferred heavy dependency
(torch, the optional ``train`` extra; a service's own stack behind a ``vgf`` sub-command), marked on
its line with a ``# deferred: <why>`` comment."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import ROOT

SOURCES = ("proto", "common", "services", "sim", "pipeline", "bench", "examples")


def imports_inside_functions(path: Path) -> list[tuple[int, str]]:
    """``(line, source)`` of every import statement inside a function of ``path`` without a
    ``# deferred:`` comment on its line."""
    text = path.read_text()
    lines = text.splitlines()
    found = []
    for fn in ast.walk(ast.parse(text)):
        if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        for node in ast.walk(fn):
            if isinstance(node, ast.Import | ast.ImportFrom):
                line = lines[node.lineno - 1]
                if "# deferred:" not in line:
                    found.append((node.lineno, line.strip()))
    return sorted(set(found))


def test_the_checker_finds_an_unmarked_import_and_accepts_a_marked_one(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\n\n\ndef f():\n    import json\n    import torch  # deferred: the train extra\n")
    assert imports_inside_functions(f) == [(5, "import json")]


def test_no_import_inside_a_function_unless_marked_deferred():
    bad = {
        str(p.relative_to(ROOT)): hits
        for pkg in SOURCES
        for p in sorted((ROOT / pkg).rglob("*.py"))
        if (hits := imports_inside_functions(p))
    }
    assert not bad, "\n".join(f"{f}:{n}: {src}" for f, hits in bad.items() for n, src in hits)
