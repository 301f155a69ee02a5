"""The house's floors: every import between project packages points down.

The floors, bottom to top: ``affprobe`` (the core), ``prompts``, then the two halves
(``probing``, ``segmentation``) side by side, then ``act`` (the joining layer). A module may
import its own package and any floor below; inside ``probing``, the numerical code
(``probing.probes``, ``probing.extract``) never imports the stage configs (``probing.config``).
Every import is read, those inside functions too (the AST, not a regex). An import inside a
function is allowed only with a comment on its line saying why (a light command start-up).
"""

from __future__ import annotations

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("affprobe", "prompts", "probing", "segmentation", "act")
#: What each package may import besides itself.
ALLOWED: dict[str, frozenset[str]] = {
    "affprobe": frozenset(),
    "prompts": frozenset({"affprobe"}),
    "probing": frozenset({"affprobe", "prompts"}),
    "segmentation": frozenset({"affprobe"}),
    "act": frozenset({"affprobe", "prompts", "probing", "segmentation"}),
}
#: Module prefixes that must not import a module: the solvers and engines stay below the configs.
FORBIDDEN: tuple[tuple[str, str], ...] = (
    ("probing.probes", "probing.config"),
    ("probing.extract", "probing.config"),
)
MAX_INNER_IMPORTS = 40
MAX_FUNCTION_LINES = 100


@dataclass(frozen=True)
class Import:
    module: str  # the importing module
    target: str  # the imported module
    path: Path
    line: int
    in_function: bool
    commented: bool


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, root: Path) -> list[Import]:
    """Every import of a project module in ``path``, with where it sits."""
    source = path.read_text()
    lines = source.splitlines()
    tree = ast.parse(source)
    module = module_name(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[Import] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            targets: list[str] = []
            if isinstance(child, ast.Import):
                targets = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                if child.level:  # relative: resolve against the importing package
                    base = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    targets = [".".join(base + ([child.module] if child.module else []))]
                else:
                    targets = [child.module or ""]
            for target in targets:
                if target.split(".")[0] in PACKAGES:
                    text = lines[child.lineno - 1: child.end_lineno]
                    found.append(Import(module, target, path, child.lineno, in_function,
                                        any("#" in line for line in text)))
            visit(child, inner)

    visit(tree, False)
    return found


def package_files(root: Path) -> list[Path]:
    return sorted(p for pkg in PACKAGES if (root / pkg).is_dir()
                  for p in (root / pkg).rglob("*.py"))


def back_arrows(root: Path) -> list[str]:
    """Each import that runs up a floor (or into a forbidden module), as ``path:line a -> b``."""
    bad = []
    for path in package_files(root):
        for imp in imports_of(path, root):
            own, other = imp.module.split(".")[0], imp.target.split(".")[0]
            wrong = other != own and other not in ALLOWED[own]
            wrong = wrong or any(imp.module.startswith(low) and imp.target.startswith(high)
                                 for low, high in FORBIDDEN)
            if wrong:
                where = imp.path.relative_to(root)
                bad.append(f"{where}:{imp.line} {imp.module} -> {imp.target}")
    return bad


def test_every_import_points_down():
    assert back_arrows(ROOT) == []


@pytest.mark.parametrize(("module", "statement"), [
    ("affprobe/io.py", "from probing.store import open_store"),          # core -> half
    ("probing/probes/lbfgs.py", "from probing.config import SweepConfig"),  # solver -> config
    ("segmentation/grasp.py", "import probing.router"),                  # half -> half
    ("probing/store.py", "from act.actor import Actor"),                 # half -> joining layer
    ("prompts/splits.py", "from ..probing import store"),                # relative, upward
])
def test_a_back_arrow_is_caught(tmp_path, module, statement):
    """The checker fails on a tree with one added back-arrow, inside a function too."""
    for path in package_files(ROOT):
        copy = tmp_path / path.relative_to(ROOT)
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_text(path.read_text())
    target = tmp_path / module
    target.write_text(target.read_text() + textwrap.dedent(f"""

        def _added():
            {statement}
        """))
    bad = back_arrows(tmp_path)
    assert len(bad) == 1 and bad[0].startswith(f"{module}:"), bad


def test_inner_imports_are_few_and_say_why():
    inner = [imp for path in package_files(ROOT) for imp in imports_of(path, ROOT)
             if imp.in_function]
    silent = [f"{imp.path.relative_to(ROOT)}:{imp.line}" for imp in inner if not imp.commented]
    assert silent == [], "imports inside functions without a comment saying why"
    assert len(inner) <= MAX_INNER_IMPORTS, [f"{i.path.relative_to(ROOT)}:{i.line}" for i in inner]


def test_no_function_is_over_100_lines():
    long = []
    for path in package_files(ROOT):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({length})")
    assert long == []
