"""The package's layers: every import inside peeropt points down (or sideways within a subpackage), never up.

Layers, lowest first (docs/architecture.md draws them):
    _errors -> _geometry -> _io -> _integrate -> _autofocus, _scenes -> _robot, _refine -> _planning -> _plots
    -> _demo -> _cli
`_threads` (host work on every core) sits beside _errors, at the bottom; `_sweeps` (device sharding) beside
_integrate; `_plots` (matplotlib, lazily imported) below _demo, which draws its figures with it.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "peeropt"
LAYER = {"_errors": 0, "_threads": 0, "_geometry": 1, "_io": 2, "_integrate": 3, "_sweeps": 3, "_autofocus": 4,
         "_scenes": 4, "_robot": 5, "_refine": 5, "_planning": 6, "_plots": 7, "_demo": 8, "_cli": 9, "__init__": 10}


def _unit(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imported_units(path: Path) -> set[str]:
    """Top-level peeropt units that a module imports (relative or absolute, at any depth in the module)."""
    depth = len(path.relative_to(PKG).parts) - 1  # 0 for peeropt/x.py, 1 for peeropt/_sub/x.py
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                up = node.level - 1  # packages above the module's own
                if up > depth:
                    continue
                parts = list(path.relative_to(PKG).parts[:-1])[: depth - up] + (node.module or "").split(".")
                parts = [p for p in parts if p]
                names = [parts[0]] if parts else [a.name for a in node.names]
            elif node.module and node.module.split(".")[0] == "peeropt":
                mod = node.module.split(".")
                names = [mod[1]] if len(mod) > 1 else [a.name for a in node.names]
            else:
                continue
            found.update(n for n in names if n in LAYER)
        elif isinstance(node, ast.Import):
            for a in node.names:
                mod = a.name.split(".")
                if mod[0] == "peeropt" and len(mod) > 1 and mod[1] in LAYER:
                    found.add(mod[1])
    return found


def test_every_unit_has_a_layer():
    units = {_unit(p) for p in PKG.rglob("*.py") if "__pycache__" not in p.parts}
    assert units <= set(LAYER), sorted(units - set(LAYER))


def test_imports_point_down_the_layers():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        me = _unit(path)
        for other in _imported_units(path):
            if other != me and LAYER[other] >= LAYER[me]:
                bad.append(f"{path.relative_to(PKG)} ({me}, layer {LAYER[me]}) imports {other} "
                           f"(layer {LAYER[other]})")
    assert not bad, "\n".join(bad)


MAX_LINES = 60  # lines of code a library function may have, its docstring not counted


def _long_functions():
    for path in sorted(PKG.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            doc = ast.get_docstring(node) or ""
            first = node.body[0]
            doc_lines = first.end_lineno - first.lineno + 1 if doc and isinstance(first, ast.Expr) else 0
            code = node.end_lineno - node.lineno + 1 - doc_lines
            if code > MAX_LINES:
                yield path.relative_to(PKG), node.name, code, doc


def test_long_functions_say_why():
    """A function over MAX_LINES lines says in its docstring why its length is needed (a kernel whose speed
    needs one body, say); the others are split into named steps."""
    unexplained = [f"{path}:{name} ({code} lines)" for path, name, code, doc in _long_functions()
                   if "length" not in doc]
    assert not unexplained, "split these or say why in the docstring: " + ", ".join(unexplained)
