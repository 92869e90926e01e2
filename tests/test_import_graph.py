"""The parts' boundaries: core/ imports none of the others; service/ and clients/ do not import
training/ (nor torch); training/ does not import service/."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PARTS = ("core", "service", "clients", "training")
FORBIDDEN = {"core": {"service", "clients", "training", "torch"},
             "service": {"training", "clients", "torch"},
             "clients": {"training", "service", "torch"},
             "training": {"service", "clients"}}


def _imports(path: Path) -> set[str]:
    """Top-level package names imported anywhere in ``path`` (function bodies included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("part", PARTS)
def test_no_part_imports_what_it_must_not(part):
    files = sorted((REPO / part).rglob("*.py"))
    assert files
    bad = {str(f.relative_to(REPO)): sorted(_imports(f) & FORBIDDEN[part]) for f in files}
    assert not {k: v for k, v in bad.items() if v}


def test_the_check_sees_an_import_in_a_function_body(tmp_path):
    f = tmp_path / "x.py"
    f.write_text("def g():\n    from service.registry import LoadedModel\n")
    assert "service" in _imports(f)
