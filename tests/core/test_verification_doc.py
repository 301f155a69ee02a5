"""docs/verification.md says only what the tests assert.

Each table row names its test files (``tests/<tier>/test_x.py``, or ``test_y.py`` in the same tier
as the file before it). A row fails when a named file does not exist, or when a number in its
tolerance column is asserted in none of its files (in an ``assert``, a comparison, an
``assert_*``/``approx``/``allclose`` call or a module-level constant) (a percentage may stand as a
fraction, ``25%`` as ``0.25`` or ``0.75``, ``15 points`` as ``0.15``; ``0.2M`` as ``0.2e6``). So a
tolerance can't be written looser or tighter than the one asserted without this test failing.
"""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "verification.md"
NUMBER = re.compile(r"(?<![\w.-])(\d+(?:,\d{3})*(?:\.\d+)?(?:e-?\d+)?)(%| points?|M|x)?(?![\w.])")
FILE = re.compile(r"`((?:tests/\w+/)?test_\w+\.py)`")


def rows() -> list[tuple[int, list[str]]]:
    """``(line number, cells)`` of every data row of the document's four-column tables."""
    found = []
    for number, line in enumerate(DOC.read_text().splitlines(), 1):
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and len(cells) == 4 and not set(cells[0]) <= {"-"}:
            if cells[0] != "what":
                found.append((number, cells))
    return found


def named_files(cell: str) -> list[Path]:
    files, tier = [], None
    for name in FILE.findall(cell):
        if name.startswith("tests/"):
            tier = Path(name).parent
            files.append(ROOT / name)
        else:
            assert tier is not None, f"{name} names no tier before it"
            files.append(ROOT / tier / name)
    return files


def _numbers(node: ast.AST) -> list[float]:
    return [float(c.value) for c in ast.walk(node) if isinstance(c, ast.Constant)
            and isinstance(c.value, (int, float)) and not isinstance(c.value, bool)]


def asserted(path: Path) -> list[float]:
    """The numbers a test file asserts with: those in ``assert`` statements, comparisons,
    ``assert_*`` / ``approx`` / ``isclose`` / ``allclose`` calls, and module-level constants."""
    tree = ast.parse(path.read_text())
    found = [v for node in tree.body if isinstance(node, (ast.Assign, ast.AnnAssign))
             for v in _numbers(node)]
    for node in ast.walk(tree):
        if isinstance(node, (ast.Assert, ast.Compare)):
            found += _numbers(node)
        elif isinstance(node, ast.Call):
            name = getattr(node.func, "attr", getattr(node.func, "id", ""))
            if any(key in name for key in ("assert", "approx", "isclose", "allclose")):
                found += _numbers(node)
    return found


def written(value: str, unit: str | None) -> set[float]:
    n = float(value.replace(",", ""))
    forms = {n}
    if unit in ("%", " point", " points"):
        forms |= {n / 100, 1 - n / 100}
    if unit == "M":
        forms.add(n * 1e6)
    return forms


ROWS = rows()


def test_the_document_has_rows():
    assert len(ROWS) >= 30


@pytest.mark.parametrize(("line", "cells"), ROWS, ids=[f"line{n}" for n, _ in ROWS])
def test_row_names_real_files_and_their_tolerances(line, cells):
    files = named_files(cells[3])
    assert files, f"docs/verification.md:{line} names no test file"
    missing = [str(f.relative_to(ROOT)) for f in files if not f.is_file()]
    assert not missing, f"docs/verification.md:{line} names missing files {missing}"
    values = [v for f in files for v in asserted(f)]
    for match in NUMBER.finditer(cells[2]):
        forms = written(match.group(1), match.group(2))
        assert any(math.isclose(v, f, rel_tol=1e-9, abs_tol=1e-15) for v in values
                   for f in forms), (f"docs/verification.md:{line}: {match.group(0)!r} in "
                                     f"{cells[2]!r} is asserted nowhere in its tests")
