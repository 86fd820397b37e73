"""The package's import graph has no cycle, counting every import: module level, inside
functions and ``importlib.import_module("flownorm_vo...")`` calls.

The graph is read with :mod:`ast` (nothing is imported): an edge goes from a module to each
package module it names — ``from pkg import name`` to ``pkg.name`` when that is a module,
else to ``pkg`` itself (its ``__init__``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import flownorm_vo

PACKAGE_DIR = Path(flownorm_vo.__file__).resolve().parent


def module_files(pkg_dir: Path) -> dict[str, Path]:
    """Dotted module name → file for every ``.py`` under ``pkg_dir`` (packages by their
    ``__init__``)."""
    out: dict[str, Path] = {}
    for path in sorted(pkg_dir.rglob("*.py")):
        parts = list(path.relative_to(pkg_dir.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imported_names(tree: ast.AST, module: str, is_package: bool) -> list[list[str]]:
    """Per import statement the dotted names it may refer to, most specific first."""
    package = module if is_package else module.rpartition(".")[0]
    found: list[list[str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend([alias.name] for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.extend([f"{target}.{alias.name}", target] for alias in node.names)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.append([node.args[0].value])
    return found


def import_graph(pkg_dir: Path) -> dict[str, set[str]]:
    """Module → the package modules it imports (anywhere in its file)."""
    files = module_files(pkg_dir)

    def resolve(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in files}
    for module, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for candidates in _imported_names(tree, module, path.name == "__init__.py"):
            for name in candidates:
                if name.split(".")[0] != pkg_dir.name:
                    break
                target = resolve(name)
                if target is not None:
                    if target != module:
                        graph[module].add(target)
                    break
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_cycle_in_the_package() -> None:
    graph = import_graph(PACKAGE_DIR)
    assert len(graph) > 50  # the whole package was read
    found = cycles(graph)
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_checker_finds_cycles_through_function_imports(tmp_path: Path) -> None:
    pkg = tmp_path / "flownorm_vo"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from flownorm_vo.sub.b import B\n")
    (pkg / "a.py").write_text("def f():\n    from flownorm_vo.sub import b\n    return b\n")
    (pkg / "sub" / "b.py").write_text("import numpy\nB = 1\n\ndef g():\n"
                                      "    from ..a import f\n    return f\n")
    (pkg / "c.py").write_text("import importlib\nimportlib.import_module('flownorm_vo.d')\n")
    (pkg / "d.py").write_text("from flownorm_vo.sub import B\n")
    graph = import_graph(pkg)
    assert graph["flownorm_vo.a"] == {"flownorm_vo.sub.b"}
    assert graph["flownorm_vo.sub.b"] == {"flownorm_vo.a"}
    assert graph["flownorm_vo.c"] == {"flownorm_vo.d"}
    assert graph["flownorm_vo.d"] == {"flownorm_vo.sub"}
    assert cycles(graph) == [["flownorm_vo.a", "flownorm_vo.sub.b"]]


def test_frame_loop_module_stays_small() -> None:
    """system.py is the frame loop and its threads; the window state, mapper, trial
    ladder and helpers live in their packages (issue #17: at most 400 lines)."""
    n = len((PACKAGE_DIR / "system.py").read_text().splitlines())
    assert n <= 400, f"system.py has {n} lines"


def test_numpy_twins_follow_one_convention() -> None:
    """docs/architecture.md: the twins of ``pkg/mod.py`` live in ``pkg/mod_reference.py``
    (same function names); no inline ``*_ref`` twins, no catch-all ``reference.py``."""
    twins = sorted(PACKAGE_DIR.rglob("*_reference.py"))
    assert len(twins) >= 10
    for path in twins:
        mirrored = path.with_name(path.name.removesuffix("_reference.py") + ".py")
        assert mirrored.is_file(), f"{path.relative_to(PACKAGE_DIR)} mirrors no module"
    assert not list(PACKAGE_DIR.rglob("reference.py"))
    inline = [f"{p.relative_to(PACKAGE_DIR)}:{n.name}" for p in PACKAGE_DIR.rglob("*.py")
              for n in ast.walk(ast.parse(p.read_text()))
              if isinstance(n, ast.FunctionDef) and n.name.endswith("_ref")]
    assert not inline, f"inline twins: {inline}"
