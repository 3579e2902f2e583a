"""How ``bfr.bench`` is put together: ``import bfr.bench.report`` stays torch-free, the run-folder layout is
a leaf, no module imports another's private names, and a function body imports a required dependency never
and another ``bfr.bench`` module only with a comment saying why."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import bfr.bench

BENCH = Path(bfr.bench.__file__).parent
MODULES = sorted(BENCH.glob("*.py"))
#: Third-party packages of ``pyproject.toml``'s dependencies that ``bfr.bench`` imports (scipy stays out of
#: scoring on purpose: ``bfr.bench.paper.spearman``).
REQUIRED = ("numpy", "torch", "matplotlib", "tqdm", "PIL")


def loaded_after(statement: str) -> set[str]:
    """The modules a fresh interpreter holds after ``statement``."""
    code = f"import sys\n{statement}\nprint('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(out.split())


def imports(path: Path) -> list[tuple[ast.AST, str, list[str], ast.AST | None]]:
    """(node, absolute module, imported names, enclosing function or None) of every import in a module."""
    out = []

    def visit(node: ast.AST, function: ast.AST | None) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend((child, a.name, [], function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                parent = ["bfr", "bench"][: 3 - child.level] if child.level else []  # a relative import
                module = ".".join(parent + ([child.module] if child.module else []))
                out.append((child, module, [a.name for a in child.names], function))
            visit(child, child if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else function)

    visit(ast.parse(path.read_text()), None)
    return out


def test_import_bfr_bench_report_does_not_load_torch():
    loaded = loaded_after("import bfr.bench.report")
    assert "bfr.bench.report" in loaded and "torch" not in loaded
    assert not {"bfr.bench.grid", "bfr.bench.diagnose", "bfr.bench.profile"} & loaded


def test_the_run_folder_layout_is_a_leaf():
    loaded = loaded_after("import bfr.bench.layout")
    assert "torch" not in loaded
    assert {m for m in loaded if m.startswith("bfr.bench.")} == {"bfr.bench.layout"}


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_private_name_is_imported_across_modules(path):
    private = [f"{path.name}:{node.lineno}: {name} from {module}" for node, module, names, _ in imports(path)
               if module.startswith("bfr") for name in names if name.startswith("_")]
    assert not private


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_function_bodies_import_no_required_dependency_and_say_why_they_import_bench(path):
    lines = path.read_text().splitlines()
    wrong = []
    for node, module, _, function in imports(path):
        if function is None:
            continue
        where = f"{path.name}:{node.lineno} in {function.name}(): {module}"
        if module.split(".")[0] in REQUIRED:
            wrong.append(f"{where} is a required dependency: import it at the top")
        elif module.startswith("bfr.bench"):
            said = "#" in lines[node.lineno - 1] or lines[node.lineno - 2].lstrip().startswith("#")
            if not said:
                wrong.append(f"{where}: a comment above it says what importing it at the top would cost")
    assert not wrong
