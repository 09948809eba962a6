"""Imports go one way: ``service → indexer → model``, and ``synth`` (the synthetic-data tools) above
``indexer`` and ``model``; read from the source (every ``import``, lazy ones inside functions too)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("model", "indexer", "synth", "service")
ALLOWED = {
    "model": {"model"},
    "indexer": {"indexer", "model"},
    "synth": {"synth", "indexer", "model"},
    # service/cli.py names the synth commands by module string, imported only when one runs.
    "service": {"service", "indexer", "model"},
}


def _first_party_imports(path: Path) -> set[tuple[str, int]]:
    """(top-level package, line) of every absolute import of one of :data:`PACKAGES` in ``path``."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {(n.split(".")[0], node.lineno) for n in names if n.split(".")[0] in PACKAGES}
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_go_one_way(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    wrong = [f"{f.relative_to(ROOT)}:{line} imports {top}"
             for f in files for top, line in sorted(_first_party_imports(f)) if top not in ALLOWED[package]]
    assert not wrong, "\n".join(wrong)
