"""CONTRIBUTING.md's direction rules ("The data path walks one way"), checked on the source: every import of
every module under ``src/bfr`` (at the top, inside functions and under ``TYPE_CHECKING``), parsed with ``ast``.

``ALLOWED`` is CONTRIBUTING.md's table of who may import whom (a test below checks that the two say the
same); a package that is not in it fails until it is placed there.
"""
from __future__ import annotations

import ast
import re
import sys
from pathlib import Path
from typing import Iterator, NamedTuple

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = SRC / "bfr"

#: Importable from everywhere: modules that import no other package of bfr (``bfr.geometry`` only
#: ``bfr.cli_fields``), and ``bfr``'s own names (``__version__``; its public names count as the modules that
#: define them, ``bfr._EXPORTS``).
LEAVES = {"bfr", "bfr._lazy", "bfr.cli_fields", "bfr.sparse", "bfr.geometry"}

DATA = {"bfr.data"}
REPAIR_SIDE = DATA | {"bfr.zoo", "bfr.corrupt", "bfr.config", "bfr.host", "bfr.repair"}
SCORING = REPAIR_SIDE | {"bfr.baselines", "bfr.attach", "bfr.eval", "bfr.models", "bfr.runs"}

#: Package (or top-level module) -> the packages it may import besides itself and ``LEAVES``.
ALLOWED: dict[str, set[str]] = {
    "bfr.data": set(),
    "bfr.zoo": DATA,
    "bfr.corrupt": DATA,
    "bfr.config": DATA,
    "bfr.sim": DATA | {"bfr.corrupt"},
    "bfr.host": DATA | {"bfr.corrupt", "bfr.config"},
    "bfr.repair": DATA | {"bfr.corrupt", "bfr.config"},
    "bfr.attach": REPAIR_SIDE,
    "bfr.baselines": REPAIR_SIDE | {"bfr.attach"},
    "bfr.eval": REPAIR_SIDE | {"bfr.attach"},
    "bfr.models": DATA | {"bfr.zoo", "bfr.corrupt", "bfr.eval"},
    "bfr.runs": DATA | {"bfr.zoo", "bfr.config", "bfr.attach", "bfr.models"},
    "bfr.bench": SCORING,
    "bfr.training": SCORING,
    "bfr.demo": SCORING | {"bfr.sim", "bfr.bench", "bfr.training"},
    "bfr.cli": DATA,
    # the package's public names (bfr.attach, bfr.load_host, ...), loaded on first use
    "bfr": {"bfr.attach", "bfr.config", "bfr.host", "bfr.models", "bfr.repair", "bfr.zoo"},
}
#: What the leaves themselves may import.
LEAF_ALLOWED: dict[str, set[str]] = {
    "bfr._lazy": set(), "bfr.cli_fields": set(), "bfr.sparse": set(), "bfr.geometry": {"bfr.cli_fields"},
}


class Import(NamedTuple):
    module: str  # the importing module
    line: int
    target: str  # the imported module (a public name of ``bfr`` as the module that defines it)
    text: str  # the import as written
    runtime: bool  # False under ``if TYPE_CHECKING:``


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def root_exports() -> dict[str, str]:
    """``bfr._EXPORTS``: public name -> the module that defines it."""
    for node in ast.parse((PACKAGE / "__init__.py").read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_EXPORTS" for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError("src/bfr/__init__.py has no _EXPORTS table")


EXPORTS = root_exports()


def unit(module: str) -> str:
    """The row of ``ALLOWED`` a module belongs to: ``bfr`` itself, else its package or top-level module."""
    return ".".join(module.split(".")[:2])


def resolve(name: str) -> str:
    """The module ``name`` (a dotted name from an import) refers to: the longest known module prefix."""
    while name not in MODULES and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def root_name(name: str) -> str:
    """What ``bfr.<name>`` is: a submodule, a public name's module, or ``bfr``'s own (``__version__``)."""
    if f"bfr.{name}" in MODULES:
        return f"bfr.{name}"
    return EXPORTS.get(name, "bfr")


def _type_checking_lines(tree: ast.Module) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def imports(module: str) -> Iterator[Import]:
    """Every import of bfr in ``module``, each imported name resolved to its module."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    typing_only = _type_checking_lines(tree)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    bare_root = False
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "bfr":
                    bare_root = True
                elif alias.name.startswith("bfr."):
                    bare_root |= alias.asname is None  # ``import bfr.x`` binds ``bfr`` too
                    yield Import(module, node.lineno, resolve(alias.name), f"import {alias.name}",
                                 node.lineno not in typing_only)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the importing module's package
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            if base != "bfr" and not base.startswith("bfr."):
                continue
            for alias in node.names:
                if base == "bfr":
                    target = root_name(alias.name)
                else:
                    target = resolve(f"{base}.{alias.name}")
                yield Import(module, node.lineno, target, f"from {'.' * node.level}{node.module or ''} import "
                             f"{alias.name}", node.lineno not in typing_only)
    if bare_root:  # ``import bfr``: its public names as used (``bfr.attach(...)``)
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "bfr":
                target = root_name(node.attr)
                if target != "bfr":
                    yield Import(module, node.lineno, target, f"import bfr; bfr.{node.attr}", True)


def allowed(importer: str) -> set[str]:
    row = unit(importer)
    if row in LEAF_ALLOWED:
        return LEAF_ALLOWED[row] | {row}
    return ALLOWED[row] | LEAVES | {row}


def test_every_package_has_a_row():
    rows = set(ALLOWED) | set(LEAF_ALLOWED)
    missing = sorted({unit(m) for m in MODULES} - rows)
    assert not missing, (f"{', '.join(missing)}: not in the import rules; place it in CONTRIBUTING.md's table "
                         "(\"The data path walks one way\") and in ALLOWED of tests/test_import_rules.py")


def test_imports_follow_the_direction_rules():
    violations = []
    for module in MODULES:
        for imp in imports(module):
            if unit(imp.target) not in allowed(module):
                row = unit(module)
                may = sorted((ALLOWED.get(row, set()) | LEAF_ALLOWED.get(row, set())) - {row})
                violations.append(f"{imp.module} (src/{MODULES[module].relative_to(SRC)}:{imp.line}): `{imp.text}` "
                                  f"imports {imp.target}, but {row} may import only "
                                  f"{', '.join(may) or 'no other package'}"
                                  f"{' (and the leaves)' if row not in LEAF_ALLOWED else ''}")
    assert not violations, ("imports against CONTRIBUTING.md's direction rules (move the code to the package "
                            "its importers may reach, or change the table there and in ALLOWED):\n  "
                            + "\n  ".join(violations))


def test_no_import_circle():
    """No modules import each other in a circle, also through imports inside functions (those only delay a
    circle; ``TYPE_CHECKING`` imports do not run and are left out)."""
    edges = {m: {i.target for i in imports(m) if i.runtime and i.target != m} for m in MODULES}
    edges["bfr"] = {t for t in edges["bfr"] if t == "bfr._lazy"}  # the public names load on first use
    circles, index, low, stack, on_stack = [], {}, {}, [], set()

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for module in sorted(MODULES):
        if module not in index:
            visit(module)
    detail = [f"{' <-> '.join(c)}: " + "; ".join(f"{i.module}:{i.line} `{i.text}`" for m in c for i in imports(m)
                                                 if i.runtime and i.target in c and i.target != m) for c in circles]
    assert not circles, "modules that import each other in a circle (move what both need into a module both " \
        "import):\n  " + "\n  ".join(detail)


def contributing_table() -> dict[str, set[str]]:
    """CONTRIBUTING.md's table: package -> what it may import (besides itself and the leaves)."""
    text = (ROOT / "CONTRIBUTING.md").read_text()
    start = text.index("| package | may import")
    rows = {}
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        cells = line.strip("|").split("|")
        names = re.findall(r"`(bfr[\w.]*)`", cells[0])
        targets = set(re.findall(r"`(bfr[\w.]*)`", cells[1]))
        for name in names:
            rows[name] = targets
    return rows


def test_the_rules_here_are_contributing_md_table():
    table = contributing_table()
    expected = {**{k: set(v) for k, v in ALLOWED.items()}, **LEAF_ALLOWED}
    differ = sorted(k for k in set(table) | set(expected) if table.get(k) != expected.get(k))
    assert not differ, "CONTRIBUTING.md's import table and ALLOWED / LEAF_ALLOWED differ for " + ", ".join(
        f"{k} (CONTRIBUTING.md: {sorted(table.get(k, ()))}, test: {sorted(expected.get(k, ()))})" for k in differ)


def test_the_check_sees_violations(tmp_path, monkeypatch):
    """The walk finds imports at the top, inside functions, relative ones and public names used through
    ``import bfr`` (it is no vacuous check)."""
    fake = tmp_path / "src" / "bfr" / "eval"
    fake.mkdir(parents=True)
    (tmp_path / "src" / "bfr" / "__init__.py").write_text((PACKAGE / "__init__.py").read_text())
    (fake / "__init__.py").write_text("")
    (fake / "x.py").write_text("import bfr\nfrom bfr.training import loop\nfrom ..bench import grid\n"
                               "def f():\n    from bfr.models.checkpoint import load_host\n    return bfr.load_host\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", tmp_path / "src")
    modules = {"bfr": tmp_path / "src/bfr/__init__.py", "bfr.eval": fake / "__init__.py", "bfr.eval.x": fake / "x.py",
               "bfr.training": fake / "x.py", "bfr.bench": fake / "x.py", "bfr.models.checkpoint": fake / "x.py"}
    monkeypatch.setattr(sys.modules[__name__], "MODULES", modules)
    found = {(i.line, i.target) for i in imports("bfr.eval.x") if unit(i.target) not in allowed("bfr.eval.x")}
    assert found == {(2, "bfr.training"), (3, "bfr.bench"), (5, "bfr.models.checkpoint"),
                     (6, "bfr.models.checkpoint")}, found
